"""`stp3 drive` runs: deterministic across worker counts, resumable, strict JSON."""

import json

import pytest

from data_tools.closed_loop.runner import DriveOptions, run_drive
from stp3.errors import UserError


def test_runs_are_deterministic_across_workers_and_resume(tmp_path):
    common = dict(
        world="synthetic:0",
        routes=2,
        agent="constant-velocity",
        seed=3,
        seconds=3.0,
        image_size=(64, 36),
        progress=False,
    )
    a = run_drive(DriveOptions(out=str(tmp_path / "a"), workers=1, **common))
    b = run_drive(DriveOptions(out=str(tmp_path / "b"), workers=2, **common))
    ja, jb = (tmp_path / "a" / "results.json").read_bytes(), (tmp_path / "b" / "results.json").read_bytes()
    assert ja == jb
    json.loads(ja, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert a["timing"]["routes_run"] == 2 and b["results"]["aggregate"]["routes"] == 2
    # a killed run: one route file missing -> only that route is driven again, same bytes
    (tmp_path / "a" / "routes" / "route-001.json").unlink()
    c = run_drive(DriveOptions(out=str(tmp_path / "a"), workers=1, **common))
    assert c["timing"]["routes_run"] == 1
    assert (tmp_path / "a" / "results.json").read_bytes() == ja
    # the same folder with other settings is refused
    with pytest.raises(UserError, match="other settings"):
        run_drive(DriveOptions(out=str(tmp_path / "a"), workers=1, **{**common, "seed": 4}))


def _ego_mlp_checkpoint(path, seed):
    import torch

    from stp3.builders import build_model
    from stp3.checkpoint import save_checkpoint
    from stp3.config import config_to_dict, load_config

    cfg = load_config("tiny")
    torch.manual_seed(seed)
    model = build_model(cfg, "ego-mlp")
    save_checkpoint(
        path, {"model": model.state_dict(), "config": config_to_dict(cfg), "stage": "ego-mlp", "step": 0}
    )
    return str(path)


def test_bad_drive_settings_are_refused_before_the_run_folder_is_written(tmp_path):
    from data_tools.closed_loop.world_adapter import WorldError

    common = dict(
        world="synthetic:0", routes=1, agent="constant-velocity", image_size=(64, 36), progress=False
    )
    out = tmp_path / "run"
    for bad, match in (
        ({"seconds": -1.0}, "route duration"),
        ({"seconds": float("nan")}, "route duration"),
        ({"step_limit": 0}, "--step-limit"),
        ({"agent": "expert", "checkpoint": str(tmp_path / "x.pt")}, "needs none"),
    ):
        with pytest.raises(UserError, match=match):
            run_drive(DriveOptions(out=str(out), **{**common, **bad}))
        assert not (out / "run.json").exists()
    with pytest.raises(WorldError, match="0 or more"):
        run_drive(DriveOptions(out=str(out), **{**common, "world": "synthetic:-1"}))
    # the corrected rerun into the same folder runs
    assert (
        run_drive(DriveOptions(out=str(out), seconds=3.0, step_limit=1, **common))["timing"]["routes_run"]
        == 1
    )


def test_route_file_without_scores_is_driven_again(tmp_path):
    common = dict(world="synthetic:0", routes=2, agent="constant-velocity", seconds=3.0, image_size=(64, 36))
    run_drive(DriveOptions(out=str(tmp_path), progress=False, **common))
    (tmp_path / "routes" / "route-001.json").write_text(json.dumps({"scores": {}}))
    res = run_drive(DriveOptions(out=str(tmp_path), progress=False, **common))
    assert res["timing"]["routes_run"] == 1 and res["results"]["aggregate"]["routes"] == 2


def test_a_checkpoint_replaced_at_the_same_path_is_not_resumed(tmp_path):
    ckpt = tmp_path / "mlp.pt"
    common = dict(
        world="synthetic:0", routes=1, agent="ego-mlp", seconds=3.0, image_size=(64, 36), progress=False
    )
    run_drive(DriveOptions(out=str(tmp_path / "run"), checkpoint=_ego_mlp_checkpoint(ckpt, 0), **common))
    settings = json.loads((tmp_path / "run" / "run.json").read_text())
    assert len(settings["checkpoint_sha256"]) == 64
    _ego_mlp_checkpoint(ckpt, 1)  # other weights, same path
    with pytest.raises(UserError, match="checkpoint_sha256"):
        run_drive(DriveOptions(out=str(tmp_path / "run"), checkpoint=str(ckpt), **common))
