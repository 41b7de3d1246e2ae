"""Write faults and exit statuses: an unwritable output folder is refused before the work, a full disk is one
sentence and exit 1 (not RPly noise and the bad-input code), nothing is left half-written, Ctrl-C is 130.

The full disk is real: a 64 KiB tmpfs in a private mount namespace (``unshare``), written from a subprocess.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robot.hardware.grasp_row import make_grasps
from grasping.grasp_export import ResultWriteError, _write_ply, check_destination, write_grasp_result
from grasping.grasp_query import GraspQueryResult
from grasping.ranking import RankedGrasps
from grasping.scene_cloud import SceneCloud

REPO = Path(__file__).resolve().parents[1]


def _result(n_points: int = 20_000) -> GraspQueryResult:
    rng = np.random.default_rng(0)
    cloud = SceneCloud(rng.uniform(-0.2, 0.2, (n_points, 3)), rng.uniform(0, 1, (n_points, 3)),
                       np.tile([0.0, 0.0, 1.0], (n_points, 1)))
    g = make_grasps(np.ones(3), 0.04, 0.02, 0.02, np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3)))
    ranked = RankedGrasps(g, np.arange(3), np.ones(3), np.ones(3), np.ones(3), np.ones(3, np.int64))
    return GraspQueryResult("blue mug", "handle", "mugs", "test", "part", cloud, np.ones(n_points, bool), None, None,
                            np.linspace(0, 1, n_points), ranked)


def _on_full_disk(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """Run ``code`` (python; ``sys.argv[1]`` is a folder on a 64 KiB tmpfs) as root in a private mount
    namespace, or in a user namespace mapped to root when the tests run unprivileged."""
    mount = tmp_path / "small"
    mount.mkdir()
    ns = ["unshare", "--mount"] if os.geteuid() == 0 else ["unshare", "--map-root-user", "--mount"]
    shell = 'mount -t tmpfs -o size=64k tmpfs "$1" && shift && exec "$@"'
    return subprocess.run([*ns, "sh", "-c", shell, "sh", str(mount), sys.executable, "-c", code, str(mount)],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)


def test_ply_writer_round_trips_through_open3d(tmp_path: Path):
    import open3d as o3d

    pts = np.random.default_rng(1).normal(size=(50, 3))
    cols = np.random.default_rng(2).uniform(size=(50, 3))
    _write_ply(tmp_path / "c.ply", pts, cols, np.tile([0.0, 0.0, 1.0], (50, 1)))
    pc = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), pts)
    np.testing.assert_allclose(np.asarray(pc.colors), np.round(cols * 255) / 255, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pc.normals)[:, 2], 1.0)


def test_atomic_write_makes_missing_folders_only_when_asked(tmp_path: Path):
    from robot.files import write_atomic

    assert write_atomic(tmp_path / "a" / "b.bin", b"x").read_bytes() == b"x"
    with pytest.raises(FileNotFoundError):
        write_atomic(tmp_path / "missing" / "c.bin", b"x", make_parents=False)
    assert not (tmp_path / "missing").exists()
    write_atomic(tmp_path / "a" / "b.bin", lambda f: f.write(b"yz"), make_parents=False)
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["b.bin"]  # replaced, no temporary left
    assert (tmp_path / "a" / "b.bin").read_bytes() == b"yz"


def test_full_disk_is_one_sentence_and_leaves_nothing(tmp_path: Path):
    code = ("import sys; from pathlib import Path\n"
            f"sys.path.insert(0, {str(REPO / 'tests')!r})\n"
            "from test_write_faults import _result\n"
            "from grasping.grasp_export import ResultWriteError, write_grasp_result\n"
            "out = Path(sys.argv[1]) / 'grasps'\n"
            "try:\n    write_grasp_result(_result(), out)\nexcept ResultWriteError as e:\n"
            "    print('ERROR', e); print('LEFT', sorted(p.name for p in Path(sys.argv[1]).iterdir())); sys.exit(1)\n")
    proc = _on_full_disk(code, tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "RPly" not in proc.stderr and proc.stderr.strip() == "", proc.stderr[-2000:]
    error = next(line for line in proc.stdout.splitlines() if line.startswith("ERROR"))
    assert error.endswith("grasps/scene_relevancy.ply: No space left on device"), error
    assert "LEFT []" in proc.stdout  # the staging folder is gone


def test_an_unwritable_destination_is_refused_before_the_work(tmp_path: Path, capsys):
    from grasping.grasp_cli import GraspCliArgs, main

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="is not writable"):
        check_destination(blocker / "out")
    # exit 2 before the scene is even looked for (the capture below does not exist)
    args = GraspCliArgs(output=blocker / "out", scene_gt=tmp_path / "no-capture", query="blue mug; handle")
    assert main(args) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"cannot write {blocker / 'out'}" in err and "no-capture" not in err


def test_grasp_cli_full_disk_exits_1_with_one_sentence(tmp_path: Path, monkeypatch, capsys):
    """The CLI's side: a ResultWriteError after the work is a runtime failure (1), not bad input (2)."""
    import grasping.grasp_cli as cli
    import grasping.grasp_export as export
    import grasping.grasp_query as query

    class Scene:
        name, feature_source = "mugs", "test"

        def object_names(self):
            return []

    monkeypatch.setattr(cli, "_load_scene", lambda args: Scene())
    monkeypatch.setattr(query, "run_grasp_query", lambda *a, **k: _result(10))

    def full(result, output, provenance=None, overwrite=False):
        raise ResultWriteError(f"could not write {output}/scene_relevancy.ply: No space left on device")

    monkeypatch.setattr(export, "write_grasp_result", full)
    assert cli.main(cli.GraspCliArgs(output=tmp_path / "out", scene_gt=tmp_path, query="blue mug; handle")) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"error: could not write {tmp_path / 'out'}/scene_relevancy.ply: No space left on device"


def test_sim_execute_output_may_be_a_folder_and_is_checked_first(tmp_path: Path, capsys):
    from robot.motion_planning import make_grasp_row
    from robot.sim.execute_cli import SimExecuteConfig, main

    grasps = tmp_path / "g.npy"
    np.save(grasps, make_grasp_row([0.0, 0.0, 0.3], [0, 0, -1], [0, 1, 0])[None])  # in the air: simulated, not lifted
    folder = tmp_path / "outcomes"
    folder.mkdir()
    assert main(SimExecuteConfig(scene="mugs", grasps=grasps, output=folder)) == 0
    record = json.loads((folder / "g.outcome.json").read_text())
    assert record["grasps_file"] == str(grasps) and record["executed_index"] == 0 and not record["lifted"]
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    capsys.readouterr()
    assert main(SimExecuteConfig(scene="mugs", grasps=grasps, output=blocker / "o.json")) == 2
    out = " ".join(capsys.readouterr().out.split())
    assert "cannot write" in out and "executing" not in out and "feasibility" not in out


def test_rich_markup_does_not_eat_brackets_in_an_error(tmp_path: Path, capsys):
    from robot.sim.execute_cli import SimExecuteConfig, main

    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"name": "t", "objects": [{"id": "a", "kind": "mug", "query": "mug", "color": "blue",
                                                          "position": [0, 0]}]}))
    np.save(tmp_path / "g.npy", np.zeros((1, 17)))
    assert main(SimExecuteConfig(scene=str(scene), grasps=tmp_path / "g.npy")) == 2
    assert "is not '#rrggbb' or [r, g, b]" in " ".join(capsys.readouterr().out.split())


def test_json_and_npy_errors_name_the_file(tmp_path: Path):
    from robot.hardware.grasp_row import load_grasps
    from robot.hardware.camera import CameraIntrinsics
    from robot.capture_loop import load_hand_eye
    from robot.execute_cli import load_points

    bad_npy = tmp_path / "grasps.npy"
    bad_npy.write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match=str(bad_npy)):
        load_grasps(bad_npy)
    np.save(bad_npy, np.zeros((2, 17)))
    (tmp_path / "grasps.json").write_text("{half")
    with pytest.raises(ValueError, match=str(tmp_path / "grasps.json")):
        load_grasps(bad_npy)
    for name, loader in (("cloud.npy", load_points), ("hand_eye.json", load_hand_eye), ("hand_eye.npy", load_hand_eye),
                         ("intrinsics.json", CameraIntrinsics.from_file)):
        path = tmp_path / name
        path.write_bytes(b"{not json" if name.endswith(".json") else b"not an npy file")
        with pytest.raises(ValueError, match=str(path)):
            loader(path)


def _console_scripts():
    import tomllib

    return sorted(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"].items())


@pytest.mark.parametrize("name, target", _console_scripts())
def test_ctrl_c_exits_130_without_a_traceback(name: str, target: str, monkeypatch, capsys):
    """Every console script: an interrupt anywhere in its work ends with one line and status 130."""
    import importlib

    import tyro

    module_name, func = target.split(":")
    module = importlib.import_module(module_name)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(tyro, "cli", lambda *args, **kwargs: object())
    monkeypatch.setattr(module, "main", interrupted)
    with pytest.raises(SystemExit) as info:
        getattr(module, func)()
    assert info.value.code == 130, name
    assert capsys.readouterr().err.strip() == "interrupted"
