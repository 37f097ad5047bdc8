"""atomic_write: the final name holds the old content or the complete new one, never a part."""

import os

import pytest

from stp3.files import atomic_write


def test_atomic_write_replaces_only_when_complete(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")
    with atomic_write(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name == f"report.json.tmp-{os.getpid()}"
        tmp.write_text("new")
        assert target.read_text() == "old"  # not visible until the block ends
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_atomic_write_error_keeps_old_file_and_removes_temporary(tmp_path):
    target = tmp_path / "last.pt"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_write(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
    # nothing written at all: no file appears under the final name
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(tmp_path / "new.txt"):
            raise KeyboardInterrupt
    assert not (tmp_path / "new.txt").exists()


def test_atomic_write_keep_suffix_for_format_picking_writers(tmp_path):
    import cv2
    import numpy as np

    target = tmp_path / "frame.png"
    with atomic_write(target, keep_suffix=True) as tmp:
        assert tmp.suffix == ".png"
        assert cv2.imwrite(str(tmp), np.full((4, 5, 3), 7, np.uint8))  # cv2 picks PNG from the suffix
    back = cv2.imread(str(target))
    assert back.shape == (4, 5, 3) and (back == 7).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.png"]
