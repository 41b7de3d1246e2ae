"""Load a trained ``lerftogo`` model from its ``config.yml``, from any working directory.

nerfstudio's ``eval_setup`` trusts the config: it resolves the dataset and checkpoint paths against
the current directory (``ns-train`` stores them as typed, usually relative), builds whatever model the
config names (a stock ``nerfacto`` config downloads AlexNet for LPIPS on the way), and stops with an
assertion or ``sys.exit`` when something is missing. :func:`load_trained_model` first reads the config
itself and fails with one :class:`ModelLoadError` sentence when

* the file is not YAML, or not a nerfstudio config;
* the config is not a ``lerftogo`` model (nothing is built, nothing downloaded);
* the dataset or the checkpoint cannot be found.

Paths: the checkpoint is always taken beside the config (``<config dir>/nerfstudio_models``). A
relative dataset path is resolved against the directory training ran in, recovered from where the
config lies (``<cwd>/<output_dir>/<experiment>/<method>/<timestamp>/config.yml``), and failing that
against the current directory. Configs written by this plugin store absolute paths
(:mod:`lerftogo_method.run_config`).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Literal, Optional, Tuple

__all__ = ["LoadedModel", "ModelLoadError", "load_trained_model", "read_trainer_config"]


class ModelLoadError(ValueError):
    """The config cannot be loaded as a trained ``lerftogo`` model; the message says why and what to do."""


LoadedModel = Tuple["TrainerConfig", "Pipeline", Path, int]  # noqa: F821  (nerfstudio's eval_setup tuple)


def _training_directory(config, run_dir: Path) -> Optional[Path]:
    """The directory ``ns-train`` ran in, when the config's relative run folder is the tail of ``run_dir``."""
    base = Path(str(config.get_base_dir()))
    if base.is_absolute():
        return None
    parts = base.parts
    if len(parts) > len(run_dir.parts) or run_dir.parts[len(run_dir.parts) - len(parts):] != parts:
        return None
    return Path(*run_dir.parts[: len(run_dir.parts) - len(parts)])


def _resolve_data(config, config_path: Path, run_dir: Path) -> Path:
    dm = config.pipeline.datamanager
    recorded = getattr(dm, "data", None) or config.data
    if recorded is None:
        raise ModelLoadError(f"{config_path} names no dataset (pipeline.datamanager.data is empty)")
    recorded = Path(recorded)
    candidates: List[Path] = [recorded] if recorded.is_absolute() else []
    if not recorded.is_absolute():
        cwd = _training_directory(config, run_dir)
        if cwd is not None:
            candidates.append(cwd / recorded)
        candidates.append(Path.cwd() / recorded)
    for c in candidates:
        if (c / "transforms.json").is_file() or (c.suffix == ".json" and c.is_file()):
            return c.resolve()
    tried = " nor ".join(str(c) for c in dict.fromkeys(candidates))
    raise ModelLoadError(f"the dataset {recorded} that {config_path} was trained on is not found (neither {tried} "
                         f"holds a transforms.json); the model needs its dataset's cameras to load")


def read_trainer_config(config_path: Path):
    """The ``TrainerConfig`` of a trained ``lerftogo`` run, its paths resolved (see the module docstring)."""
    import yaml

    import lerftogo_method.lerftogo_config  # noqa: F401  (registers our classes with yaml and torch.load)
    from nerfstudio.engine.trainer import TrainerConfig

    from lerftogo_method.lerftogo_model import LerfTogoModelConfig

    config_path = Path(config_path)
    if not config_path.is_file():
        raise ModelLoadError(f"no trained model config at {config_path}: pass the config.yml that ns-train wrote")
    config_path = config_path.resolve()
    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    except UnicodeDecodeError:
        raise ModelLoadError(f"{config_path} is not a text file, so not a config.yml written by ns-train") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ModelLoadError(f"{config_path} is not a readable config.yml (YAML error{where}): pass the config.yml "
                             f"that ns-train wrote") from None
    except (AttributeError, ImportError, TypeError) as err:  # a tag naming a class that does not exist here
        raise ModelLoadError(f"{config_path} names a class this installation lacks ({err}); "
                             f"it was written by another nerfstudio or plugin version") from None
    if not isinstance(config, TrainerConfig):
        raise ModelLoadError(f"{config_path} is not a nerfstudio config.yml (it holds a {type(config).__name__})")
    if not isinstance(config.pipeline.model, LerfTogoModelConfig):
        raise ModelLoadError(f"{config_path} is a {config.method_name!r} model, not a lerftogo one: the grasping stage "
                             f"needs the language field of ns-train lerftogo (or lerftogo-cpu)")
    run_dir = config_path.parent
    data = _resolve_data(config, config_path, run_dir)
    if config.data is not None:
        config.data = data
    config.pipeline.datamanager.data = data
    config.load_dir = run_dir / config.relative_model_dir
    if not sorted(config.load_dir.glob("step-*.ckpt")):
        raise ModelLoadError(f"no checkpoint beside {config_path} (nothing in {config.load_dir}): "
                             f"training did not reach its first save")
    return config


def load_trained_model(config_path: Path, eval_num_rays_per_chunk: Optional[int] = None,
                       test_mode: Literal["test", "val", "inference"] = "inference") -> LoadedModel:
    """``(config, pipeline, checkpoint path, step)`` as nerfstudio's ``eval_setup`` returns them, for a
    checked and path-resolved ``lerftogo`` config; :class:`ModelLoadError` otherwise."""
    import torch

    from lerftogo_method.lerftogo_config import lerftogo, lerftogo_cpu

    config = read_trainer_config(config_path)
    # As nerfstudio's eval_setup does, the datamanager is the method's current one; read from our own two method
    # specifications, not nerfstudio's method_configs, whose plugin discovery costs ~3 s on every query start.
    methods = {"lerftogo": lerftogo, "lerftogo-cpu": lerftogo_cpu}
    if config.method_name in methods:
        config.pipeline.datamanager._target = methods[config.method_name].config.pipeline.datamanager._target
    if eval_num_rays_per_chunk:
        config.pipeline.model.eval_num_rays_per_chunk = eval_num_rays_per_chunk
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    pipeline = config.pipeline.setup(device=device, test_mode=test_mode)
    pipeline.eval()
    checkpoint, step = _load_checkpoint(config, pipeline)
    return config, pipeline, checkpoint, step


def _load_checkpoint(config, pipeline) -> Tuple[Path, int]:
    """Load ``config.load_step`` (default: the latest ``step-*.ckpt`` in ``config.load_dir``) into ``pipeline``.
    What nerfstudio's ``eval_load_checkpoint`` does; its module imports ``method_configs`` (plugin discovery,
    ~3 s) on every query start, so it is not used."""
    import torch

    steps = {int(p.stem.split("-", 1)[1]): p for p in Path(config.load_dir).glob("step-*.ckpt") if p.stem.split("-", 1)[1].isdigit()}
    step = config.load_step if config.load_step is not None else max(steps, default=None)
    path = steps.get(step) if step is not None else None
    if path is None:
        raise ModelLoadError(f"no checkpoint step-{step}.ckpt in {config.load_dir}" if step is not None else
                             f"no checkpoint in {config.load_dir}: training did not reach its first save")
    state = torch.load(path, map_location="cpu")
    pipeline.load_pipeline(state["pipeline"], state["step"])
    return path, int(step)
