"""The failure funnel's stage attribution on hand-built cases (Mugs ground truth: the blue mug's handle)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lerftogo_eval.funnel import FunnelConfig, QueryEvidence, failure_stage
from robot.motion_planning import make_grasp_row


@pytest.fixture(scope="module")
def mugs(mugs_capture: Path):
    from grasping.ground_truth_scene import GroundTruthSceneConfig

    gt = GroundTruthSceneConfig().setup(mugs_capture)

    def samples(object_id: str, part: str = None) -> np.ndarray:
        ks = [k for k in range(gt.labels.num_labels)
              if gt.labels.object_ids[k] == object_id and (part is None or gt.labels.part_names[k] == part)]
        return gt.surface_points[np.isin(gt.surface_labels, ks)]

    handle, body = samples("blue_mug", "handle"), samples("blue_mug", "body")
    axis = body[:, :2].mean(axis=0)
    tip = handle[np.argmax(np.linalg.norm(handle[:, :2] - axis, axis=1))]
    out = np.append(tip[:2] - axis, 0.0)
    out /= np.linalg.norm(out)
    down = np.array([0.0, 0.0, -1.0])
    on_handle = make_grasp_row(tip + np.array([0, 0, 0.005]), down, out, width=0.02, height=0.022, depth=0.015)
    rim = body[np.argmin((body[:, :2] - axis) @ out[:2])]
    on_body = make_grasp_row(rim + np.array([0, 0, 0.002]), down, out, width=0.02, height=0.022, depth=0.015)
    cloud = np.concatenate([handle, body, samples("white_mug")])
    mask = np.r_[np.ones(len(handle) + len(body), bool), np.zeros(len(cloud) - len(handle) - len(body), bool)]
    obj = np.concatenate([handle, body])
    relevancy = np.r_[np.ones(len(handle)), np.zeros(len(body))]
    seed = body[len(body) // 2]
    return dict(gt=gt, handle=handle, body=body, cloud=cloud, mask=mask, obj=obj, relevancy=relevancy, seed=seed,
                on_handle=on_handle, on_body=on_body, white=samples("white_mug"))


def evidence(m, **changes) -> QueryEvidence:
    base = dict(expect_object="blue_mug", expect_part="handle", cloud_points=m["cloud"], object_mask=m["mask"],
                object_found=True, seed=m["seed"], object_points=m["obj"], part_relevancy=m["relevancy"],
                grasps=np.stack([m["on_handle"], m["on_body"]]), selected=0, success=False)
    base.update(changes)
    return QueryEvidence(**base)


def test_success_is_no_loss(mugs):
    assert failure_stage(mugs["gt"], evidence(mugs, success=True)).stage == "none"


def test_a_part_missing_from_the_cloud_is_coverage(mugs):
    ev = evidence(mugs, cloud_points=np.concatenate([mugs["body"], mugs["white"]]),
                  object_mask=np.r_[np.ones(len(mugs["body"]), bool), np.zeros(len(mugs["white"]), bool)])
    rec = failure_stage(mugs["gt"], ev)
    assert rec.stage == "coverage" and rec.measures["part_points_in_cloud"] == 0


def test_a_missed_object_or_a_seed_on_another_is_semantics(mugs):
    assert failure_stage(mugs["gt"], evidence(mugs, object_found=False)).stage == "semantics"
    rec = failure_stage(mugs["gt"], evidence(mugs, seed=mugs["white"][0]))
    assert rec.stage == "semantics" and rec.measures["seed_object"] == "white_mug"


def test_a_mask_missing_the_part_is_mask(mugs):
    mask = mugs["mask"].copy()
    mask[: len(mugs["handle"])] = False  # the flood fill stopped at the handle
    rec = failure_stage(mugs["gt"], evidence(mugs, object_mask=mask))
    assert rec.stage == "mask" and rec.measures["mask_part_share"] == 0.0


def test_part_relevancy_off_the_part_is_semantics(mugs):
    rec = failure_stage(mugs["gt"], evidence(mugs, part_relevancy=1.0 - mugs["relevancy"]))
    assert rec.stage == "semantics" and rec.measures["top_relevancy_part_share"] < 0.5


def test_no_proposal_on_the_part_is_proposals(mugs):
    rec = failure_stage(mugs["gt"], evidence(mugs, grasps=mugs["on_body"][None], selected=0))
    assert rec.stage == "proposals" and rec.measures["on_part_proposals"] == 0


def test_an_executed_on_part_grasp_that_failed_is_execution(mugs):
    assert failure_stage(mugs["gt"], evidence(mugs, selected=0)).stage == "execution"


def test_a_grasp_on_the_wrong_part_is_ranking_or_feasibility(mugs):
    """The body grasp ranked first and was executed; the handle grasp below it was feasible (ranking) or not."""
    grasps = np.stack([mugs["on_body"], mugs["on_handle"]])
    asked = []

    def feasible(indices):
        asked.extend(indices)
        return [(True, "ok") for _ in indices]

    rec = failure_stage(mugs["gt"], evidence(mugs, grasps=grasps, selected=0), feasible)
    assert rec.stage == "ranking" and asked == [1] and rec.measures["first_feasible_on_part"] == 1

    rec = failure_stage(mugs["gt"], evidence(mugs, grasps=grasps, selected=0),
                        lambda idx: [(False, "palm hits the scene point cloud at the grasp pose") for _ in idx])
    assert rec.stage == "feasibility" and rec.measures["infeasible_on_part_reasons"] == [["palm hits the scene point cloud", 1]]
    # nothing executed at all: the on-part grasp was tried and refused
    rec = failure_stage(mugs["gt"], evidence(mugs, grasps=grasps, selected=None,
                                             tried_reasons={0: "unreachable", 1: "left finger pad goes below the table top"}))
    assert rec.stage == "feasibility" and rec.measures["infeasible_on_part_reasons"][0][0] == "left finger pad goes below the table top"


def test_thresholds_are_the_config(mugs):
    """A looser mask share lets a half-masked part through to the next stage."""
    mask = mugs["mask"].copy()
    n = len(mugs["handle"])
    mask[: n // 2 + n // 4] = False  # about a quarter of the handle left
    assert failure_stage(mugs["gt"], evidence(mugs, object_mask=mask)).stage == "mask"
    assert failure_stage(mugs["gt"], evidence(mugs, object_mask=mask), config=FunnelConfig(mask_share=0.2)).stage == "execution"
