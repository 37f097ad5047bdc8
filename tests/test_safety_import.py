"""Crafted checkpoints against the two readers: the restricted unpickler of `stp3 import-checkpoint` (numpy only
through vetted dtypes and plain bytes, a budget on operations, expansion, depth and record sizes) and our own
checkpoints (a config that expands exponentially or holds itself is refused before anything walks it). Every
crafted file is made here; the commands run in a forked child with a timeout, so that a crash or a hang fails the
test instead of ending or stalling the test run.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import shutil
import signal
import struct
import time
import zipfile

import numpy as np
import pytest
import torch

from stp3.checkpoint import expansion_problem, load_checkpoint
from stp3.compat import official
from stp3.compat.official import OfficialCheckpointError, network_state, read_reference_checkpoint
from stp3.config import config_to_dict, load_config
from stp3.errors import UserError
from stp3cli.main import main


def in_child(fn, timeout=30):
    """``fn()`` in a forked child of this process (torch is already imported, so it starts at once): its return
    value (JSON data), or ("signal", N) when the child crashed. A child still running after ``timeout`` seconds
    is killed and the test fails: a hang is a failure, not a stalled test run."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report and leave without running the parent's clean-up
        try:
            os.close(r)
            torch.set_num_threads(1)  # no OpenMP pool inherited from the parent across the fork
            os.write(w, json.dumps(fn()).encode())
        finally:
            os._exit(0)
    os.close(w)
    deadline = time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            os.close(r)
            raise AssertionError(f"still running after {timeout} s")
        time.sleep(0.05)
    with os.fdopen(r) as f:
        report = f.read()
    if os.WIFSIGNALED(status):
        return ["signal", os.WTERMSIG(status)]
    return json.loads(report) if report else ["no report", 0]


def stp3(*args, timeout=30):
    """`stp3 ARGS` in a forked child (:func:`in_child`): (exit status, stderr lines); a crash is a negative
    status."""

    def run():
        code, err = 1, io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                main([str(a) for a in args])
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
        return [code, err.getvalue()]

    code, err = in_child(run, timeout)
    if code == "signal":
        return -err, []
    return code, [ln for ln in err.strip().splitlines() if ln.strip()]


def refusal(fn, *args) -> str:
    """The message of the UserError that ``fn(*args)`` raises, run in a forked child (a hang fails the test)."""

    def run():
        try:
            fn(*args)
        except UserError as e:
            return [type(e).__name__, str(e)]
        return ["no error", ""]

    kind, message = in_child(run)
    assert kind in ("UserError", "OfficialCheckpointError"), (kind, message)
    return message


def one_line(rc, err, *needles):
    assert rc == 2, (rc, err)
    assert len(err) == 1 and err[0].startswith("error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])


def lightning(hp=None, state=None, **extra) -> dict:
    return {"state_dict": state or {"model.w": torch.ones(2)}, "hyper_parameters": hp or {"A": 1}, **extra}


# ---------------------------------------------------------------------------------------------- numpy


class _Dtype:
    """Pickles as numpy.dtype(code, False, True) + BUILD(state): what numpy writes, with ``state`` chosen here."""

    def __init__(self, code, state):
        self.code, self.state = code, state

    def __reduce__(self):
        return (np.dtype, (self.code, False, True), self.state)


class _Array:
    """Pickles as numpy's _reconstruct(ndarray, (0,), b'b') + BUILD((1, shape, dtype, False, raw))."""

    def __init__(self, shape, dtype, raw):
        self.shape, self.dtype, self.raw = shape, dtype, raw

    def __reduce__(self):
        return (
            np.core.multiarray._reconstruct,
            (np.ndarray, (0,), b"b"),
            (1, self.shape, self.dtype, False, self.raw),
        )


class _SetOf:
    """Pickles as builtins.set(x): an allowed constructor that iterates what it is given."""

    def __init__(self, x):
        self.x = x

    def __reduce__(self):
        return (set, (self.x,))


# object dtype's flags without NPY_LIST_PICKLE (0x02): numpy then takes plain bytes as object pointers
_POINTER_FLAGS = 0x3F & ~0x02


def test_object_pointers_from_file_bytes_are_refused_not_dereferenced(tmp_path):
    """A dtype whose flags a BUILD rewrote, an array built from raw bytes with it, and a set() that walks the
    array's 'objects': the import ends with one line instead of dereferencing 0x4141414141414141."""
    evil = _Dtype("O", (3, "|", None, None, None, 8, 8, _POINTER_FLAGS))
    raw = struct.pack("<Q", 0x4141414141414141)
    src = tmp_path / "pointers.ckpt"
    torch.save(lightning(hp={"A": _SetOf(_Array((1,), evil, raw))}), src)
    rc, err = stp3("import-checkpoint", "--official", src, "--out", tmp_path / "o.pt")
    one_line(rc, err, str(src), "refused", "numpy dtype 'O'")
    assert not (tmp_path / "o.pt").exists()


def test_a_plain_dtype_with_rewritten_flags_is_refused(tmp_path):
    flagged = _Dtype("f8", (3, "<", None, None, None, -1, -1, _POINTER_FLAGS))
    torch.save(lightning(hp={"A": _Array((1,), flagged, b"\0" * 8)}), tmp_path / "f.ckpt")
    with pytest.raises(OfficialCheckpointError, match="never writes"):
        read_reference_checkpoint(tmp_path / "f.ckpt")


@pytest.mark.parametrize(
    "shape, raw, needle",
    [((4,), b"\0" * 8, "from 8 bytes, not 32"), ((1,), [1.0], "not from plain bytes"), ((-1,), b"", "shape")],
)
def test_array_data_must_be_exactly_its_bytes(tmp_path, shape, raw, needle):
    d = _Dtype("f8", np.dtype("<f8").__reduce__()[2])
    torch.save(lightning(hp={"A": _Array(shape, d, raw)}), tmp_path / "a.ckpt")
    with pytest.raises(OfficialCheckpointError, match=needle):
        read_reference_checkpoint(tmp_path / "a.ckpt")


def test_numpy_values_numpy_wrote_still_load(tmp_path):
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    big = np.arange(3, dtype=">i8")
    torch.save(
        lightning(callbacks={"a": arr, "b": big, "s": np.float64(2.5), "t": np.int64(7)}), tmp_path / "n.ckpt"
    )
    got = read_reference_checkpoint(tmp_path / "n.ckpt")["callbacks"]
    assert got["a"].dtype == np.float32 and np.array_equal(got["a"], arr)
    assert got["b"].dtype == np.dtype(">i8") and np.array_equal(got["b"], big)
    assert got["s"] == 2.5 and got["t"] == 7 and isinstance(got["s"], np.float64)


# ---------------------------------------------------------------------------------------------- budgets


def _bomb(levels: int) -> list:
    """A list whose two entries are one list, level after level: 2**levels leaves when walked as a tree."""
    x: list = [0]
    for _ in range(levels):
        x = [x, x]
    return x


def _cycle() -> list:
    x: list = []
    x.append(x)
    return x


def test_importer_memo_bomb_is_refused_at_once(tmp_path):
    src = tmp_path / "bomb.ckpt"
    torch.save(lightning(hp={"A": _bomb(40)}), src)
    assert src.stat().st_size < 4096
    t0 = time.perf_counter()
    rc, err = stp3("import-checkpoint", "--official", src, "--out", tmp_path / "o.pt")
    one_line(rc, err, str(src), "memo bomb")
    assert time.perf_counter() - t0 < 30


@pytest.mark.parametrize("what, needle", [("cycle", "holds itself"), ("deep", "levels deep")])
def test_importer_refuses_self_reference_and_depth(tmp_path, what, needle):
    value = _cycle() if what == "cycle" else _deep(200)
    torch.save(lightning(hp={"A": value}), tmp_path / "c.ckpt")
    assert needle in refusal(read_reference_checkpoint, tmp_path / "c.ckpt")


def _deep(n: int) -> list:
    x: list = []
    for _ in range(n):
        x = [x]
    return x


def test_importer_operation_budget(tmp_path, monkeypatch):
    torch.save(lightning(hp={"A": list(range(2000))}), tmp_path / "l.ckpt")
    read_reference_checkpoint(tmp_path / "l.ckpt")  # within the real budget
    monkeypatch.setattr(official, "PICKLE_OPS_LIMIT", 1000)
    with pytest.raises(OfficialCheckpointError, match="more than 1,000 operations"):
        read_reference_checkpoint(tmp_path / "l.ckpt")


def test_importer_refuses_records_that_unpack_to_more_than_the_file(tmp_path):
    """A zip record compressed from 16 MB of zeros: refused from the zip directory, before torch reads it."""
    plain = tmp_path / "plain.ckpt"
    torch.save(lightning(state={"model.w": torch.zeros(4 << 20)}), plain)
    packed = tmp_path / "packed.ckpt"
    with zipfile.ZipFile(plain) as zin, zipfile.ZipFile(packed, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    assert packed.stat().st_size < (1 << 20)
    with pytest.raises(OfficialCheckpointError, match="unpack to"):
        read_reference_checkpoint(packed)


def test_expansion_problem_counts_shared_containers_without_walking_them():
    assert expansion_problem({"a": [1, 2], "b": [[3]] * 3}) is None
    shared = [1, 2, 3]
    assert expansion_problem([shared] * 10) is None  # sharing that stays small is fine (tied weights...)
    assert "memo bomb" in expansion_problem(_bomb(50))
    assert "holds itself" in expansion_problem({"k": _cycle()})
    assert "levels deep" in expansion_problem(_deep(100))
    assert expansion_problem(_bomb(10), max_nodes=5000) is None  # 2**11 - 1 containers + 1024 leaves
    assert expansion_problem(_bomb(13), max_nodes=5000) is not None


# ---------------------------------------------------------------------------------------------- our checkpoints


@pytest.fixture
def bomb_checkpoint(tmp_path):
    """One of our checkpoints (the tiny config, no tensors needed) with a memo bomb under an unknown config key."""
    data = copy.deepcopy(config_to_dict(load_config("tiny")))
    data["optim"]["evil"] = _bomb(36)
    path = tmp_path / "bomb.pt"
    torch.save({"model": {}, "config": data, "stage": "ego-mlp", "step": 0}, path)
    assert path.stat().st_size < 64 << 10
    return path


def test_own_checkpoint_memo_bomb_is_refused_before_the_config_check(bomb_checkpoint):
    t0 = time.perf_counter()
    assert "memo bomb" in refusal(load_checkpoint, bomb_checkpoint)
    assert time.perf_counter() - t0 < 10


def test_own_checkpoint_that_holds_itself_is_refused(tmp_path):
    data = config_to_dict(load_config("tiny"))
    data["optim"]["evil"] = _cycle()
    torch.save({"model": {}, "config": data}, tmp_path / "c.pt")
    assert "holds itself" in refusal(load_checkpoint, tmp_path / "c.pt")


def test_eval_refuses_a_memo_bomb_checkpoint_with_one_line(bomb_checkpoint, tmp_path):
    rc, err = stp3(
        "eval",
        "--checkpoint",
        bomb_checkpoint,
        "--cache",
        tmp_path / "none",
        "--out",
        tmp_path / "e",
        timeout=90,
    )
    one_line(rc, err, str(bomb_checkpoint), "memo bomb")
    assert not (tmp_path / "e").exists()


def test_train_resume_refuses_a_memo_bomb_checkpoint_with_one_line(bomb_checkpoint, tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(bomb_checkpoint, run / "checkpoints" / "last.pt")
    rc, err = stp3(
        "train",
        "--cache",
        tmp_path / "none",
        "--config",
        "tiny",
        "--stage",
        "ego-mlp",
        "--out",
        run,
        "--resume",
    )
    one_line(rc, err, str(run / "checkpoints" / "last.pt"), "memo bomb")
    assert not (run / "config.yaml").exists() and not (run / "metrics.jsonl").exists()


def test_drive_refuses_a_memo_bomb_ego_mlp_checkpoint_with_one_line(bomb_checkpoint, tmp_path):
    rc, err = stp3(
        "drive",
        "--world",
        "synthetic:0",
        "--agent",
        "ego-mlp",
        "--checkpoint",
        bomb_checkpoint,
        "--routes",
        "1",
        "--out",
        tmp_path / "d",
        timeout=90,
    )
    one_line(rc, err, str(bomb_checkpoint), "memo bomb")


# ---------------------------------------------------------------------------------------------- import-checkpoint


def test_nan_weights_are_refused_naming_the_tensor():
    state = {"model.a.weight": torch.ones(3), "model.b.bias": torch.tensor([0.0, float("nan"), float("inf")])}
    with pytest.raises(OfficialCheckpointError, match=r"'model\.b\.bias' holds 2 NaN / Inf values of 3"):
        network_state({"state_dict": state}, "src.ckpt")
    assert set(network_state({"state_dict": {"model.a.weight": torch.ones(3)}}, "s")) == {"a.weight"}


def test_a_directory_as_official_is_named_as_such(tmp_path):
    rc, err = stp3("import-checkpoint", "--official", tmp_path, "--out", tmp_path / "o.pt")
    one_line(rc, err, "is a directory, expected a checkpoint file")
    assert not (tmp_path / "o.pt").exists()


def test_an_existing_out_is_refused_unless_forced(tmp_path):
    out = tmp_path / "mine.pt"
    out.write_bytes(b"my own checkpoint")
    src = tmp_path / "ref.ckpt"
    torch.save(lightning(), src)
    rc, err = stp3("import-checkpoint", "--official", src, "--out", out)
    one_line(rc, err, str(out), "already exists", "--force")
    # --force passes that check; the import still fails on this file (no ST-P3 config) and leaves out alone
    rc, err = stp3("import-checkpoint", "--official", src, "--out", out, "--force")
    one_line(rc, err, "not an ST-P3 checkpoint")
    assert out.read_bytes() == b"my own checkpoint"
