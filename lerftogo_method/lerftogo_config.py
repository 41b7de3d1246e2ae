"""``ns-train lerftogo`` and ``ns-train lerftogo-cpu``: method specifications for nerfstudio's entry points.

Built from nerfstudio's component configs directly: importing ``nerfstudio.configs.method_configs``
from a plugin is circular (it discovers plugins) and costs seconds.

* ``lerftogo`` — the paper's settings (GPU): 2k steps, 4096 rays per batch, staged depth regularization
  (settle 500, ramp 1500), ZoeDepth prior.
* ``lerftogo-cpu`` — sized for a laptop CPU and the simulated captures: a few hundred steps on small
  batches and grids, the schedule compressed to match, no camera-pose optimization (simulated poses
  are exact: pass ``--pipeline.model.camera-optimizer.mode SO3xR3`` for a real capture) and the
  ``oracle-depth`` prior, which needs the depth files that ``lerftogo-sim-capture`` writes (use
  ``--pipeline.datamanager.mono-depth.extractor`` to change it).

Both end when training ends (the viewer, bound to 127.0.0.1, closes with it unless
``--viewer.quit-on-train-completion False``), check the dataset before writing the run folder and
store absolute paths in ``config.yml`` (:mod:`lerftogo_method.run_config`).
"""

from __future__ import annotations

from dataclasses import dataclass

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from lerftogo_method.checkpoint_compat import register_checkpoint_safe_globals
from lerftogo_method.datamanager import LerfTogoDataManagerConfig
from lerftogo_method.language_field import LanguageFieldConfig
from lerftogo_method.lerftogo_model import TABLETOP_FAR_PLANE_M, LerfTogoModelConfig
from lerftogo_method.mono_depth import MonoDepthConfig
from lerftogo_method.run_config import LerfTogoTrainerConfig
from lerftogo_method.schedule import StagedScheduleConfig
from lerftogo_method.depth_ranking import DepthRankingPixelSamplerConfig

register_checkpoint_safe_globals()


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """nerfstudio's Adam, run as torch's fused kernel: the same update (to float rounding, 1.2e-7 after 20 identical
    updates) in one pass over each parameter instead of a dozen, which matters for hash tables of millions of rows.
    ``lerftogo-cpu`` on 2 cores: the optimizers' share of a geometry step 8.4-11.6 -> 2.9-3.9 ms, of a tail step
    4.0-8.0 -> 1.4-2.6 ms (``benchmarks/bench_cpu_training_step.py``); CUDA has the same kernel."""

    fused: bool = True
    """``torch.optim.Adam(fused=...)``; False restores torch's default implementation."""


def _optimizers(max_steps: int) -> dict:
    return {
        "proposal_networks": {
            "optimizer": FusedAdamOptimizerConfig(lr=1e-2, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=max(max_steps, 1) * 10),
        },
        "fields": {
            "optimizer": FusedAdamOptimizerConfig(lr=1e-2, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=max(max_steps, 1) * 10),
        },
        "language": {  # the paper: weight decay 1e-7 on the language field
            "optimizer": FusedAdamOptimizerConfig(lr=1e-2, eps=1e-15, weight_decay=1e-7),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-3, max_steps=max(max_steps, 1) * 10),
        },
        "camera_opt": {
            "optimizer": FusedAdamOptimizerConfig(lr=1e-3, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=max_steps),
        },
    }


def _viewer(num_rays_per_chunk: int) -> ViewerConfig:
    """The training viewer: on this machine only (127.0.0.1; ``--viewer.websocket-host 0.0.0.0`` shares it),
    closed when training ends so that ``ns-train ... && lerftogo-grasp ...`` runs through
    (``--viewer.quit-on-train-completion False`` keeps it up; ``ns-viewer --load-config`` reopens a run)."""
    return ViewerConfig(num_rays_per_chunk=num_rays_per_chunk, websocket_host="127.0.0.1", quit_on_train_completion=True)


def lerftogo_paper_config() -> LerfTogoTrainerConfig:
    steps = 2000
    return LerfTogoTrainerConfig(
        method_name="lerftogo",
        steps_per_eval_batch=500,
        steps_per_save=1000,
        max_num_iterations=steps,
        mixed_precision=True,
        pipeline=VanillaPipelineConfig(
            datamanager=LerfTogoDataManagerConfig(train_num_rays_per_batch=4096, eval_num_rays_per_batch=4096,
                                                  clip_extractor="openclip", dino_extractor="dino"),
            model=LerfTogoModelConfig(
                eval_num_rays_per_chunk=1 << 15,
                average_init_density=0.01,
                far_plane_m=TABLETOP_FAR_PLANE_M,
                camera_optimizer=CameraOptimizerConfig(mode="SO3xR3"),
            ),
        ),
        optimizers=_optimizers(steps),
        viewer=_viewer(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


def lerftogo_cpu_config() -> LerfTogoTrainerConfig:
    geometry_steps, steps = 600, 2400  # then 1 800 language-only steps on the frozen geometry (schedule.py)
    return LerfTogoTrainerConfig(
        method_name="lerftogo-cpu",
        steps_per_eval_batch=200,
        steps_per_eval_image=600,
        steps_per_eval_all_images=100000,
        steps_per_save=300,
        max_num_iterations=steps,
        mixed_precision=False,
        machine=MachineConfig(device_type="cpu"),
        pipeline=VanillaPipelineConfig(
            datamanager=LerfTogoDataManagerConfig(
                train_num_rays_per_batch=1024,
                eval_num_rays_per_batch=1024,
                pixel_sampler=DepthRankingPixelSamplerConfig(),
                mono_depth=MonoDepthConfig(extractor="oracle-depth"),
                clip_extractor="oracle-clip",
                dino_extractor="oracle-dino",
            ),
            model=LerfTogoModelConfig(
                eval_num_rays_per_chunk=1 << 12,
                average_init_density=0.01,
                far_plane_m=TABLETOP_FAR_PLANE_M,
                large_heads=False,
                num_levels=12,
                max_res=512,
                log2_hashmap_size=16,
                num_proposal_samples_per_ray=(96, 48),
                num_nerf_samples_per_ray=32,
                proposal_net_args_list=[
                    {"hidden_dim": 16, "log2_hashmap_size": 15, "num_levels": 5, "max_res": 128, "use_linear": False},
                    {"hidden_dim": 16, "log2_hashmap_size": 15, "num_levels": 5, "max_res": 256, "use_linear": False},
                ],
                proposal_warmup=600,
                schedule=StagedScheduleConfig(settle_steps=100, ramp_steps=250, geometry_steps=geometry_steps),
                language=LanguageFieldConfig(num_levels=12, log2_hashmap_size=16, clip_hidden_dim=128, dino_hidden_dim=128),
                # Simulated poses are exact; for a real capture turn this back on (SO3xR3).
                camera_optimizer=CameraOptimizerConfig(mode="off"),
            ),
        ),
        optimizers=_optimizers(geometry_steps),  # the learning rates of 600-step training, tail or not
        viewer=_viewer(num_rays_per_chunk=1 << 12),
        vis="viewer",
    )


lerftogo = MethodSpecification(
    config=lerftogo_paper_config(),
    description="LERF-TOGO geometry: Nerfacto + pure-torch hash grids, staged depth ranking, gradient scaling (paper settings).",
)

lerftogo_cpu = MethodSpecification(
    config=lerftogo_cpu_config(),
    description="LERF-TOGO sized for a CPU and simulated captures (a few minutes; oracle depth prior).",
)
