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
