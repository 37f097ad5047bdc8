"""stp3 preprocess: resume after SIGKILL, bad inputs (corrupt image, missing map expansion, missing CAN bus,
unknown split), --check on a truncated file, shards."""

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from data_tools.preprocess import PreprocessOptions, parse_shard, run_preprocess
from stp3.config import load_config
from stp3.data import cache
from stp3.data.dataset import SequenceDataset
from stp3.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def cli(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "stp3cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
        cwd=ROOT,
    )


@pytest.fixture
def world_copy(synth_world, tmp_path):
    dst = tmp_path / "world"
    shutil.copytree(synth_world.dataroot, dst)
    return dst


def val_scene(synth_world):
    return next(s for s in synth_world.summary.scenes if s.split == "val")


def opts(dataroot, out, version, **kw):
    return PreprocessOptions(
        dataroot=str(dataroot), version=version, out=str(out), splits=("val",), progress=False, **kw
    )


def test_sigkill_then_rerun_equals_uninterrupted(synth_cache, tmp_path):
    world = synth_cache.synth
    out = tmp_path / "cache"
    args = [
        "preprocess",
        "--dataroot",
        str(world.dataroot),
        "--version",
        world.version,
        "--out",
        str(out),
        "--config",
        "tiny",
        "--cache-images",
        "--splits",
        "train,val",
        "--no-progress",
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "stp3cli", *args],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t0 = time.time()
    while time.time() - t0 < 120 and proc.poll() is None:
        if list(out.glob("*.h5")):  # one scene done, the next one half written
            break
        time.sleep(0.05)
    assert proc.poll() is None, "preprocess finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = list(out.glob("*.h5"))
    assert 1 <= len(done) < 4
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    assert "already complete" in r.stdout
    assert not list(out.glob("*.tmp-*"))
    ref = {p.name: cache.hash_scene(p) for p in synth_cache.cache_dir.glob("*.h5")}
    got = {p.name: cache.hash_scene(p) for p in out.glob("*.h5")}
    assert got == ref and len(got) == 4
    m = cache.read_manifest(out)
    assert m["n_scenes"] == 4 and m["n_samples"] == synth_cache.world.n_samples


def test_corrupt_image_skips_that_sample(synth_world, world_copy, tmp_path):
    sc = val_scene(synth_world)
    st = sc.samples[3]
    nusc_sd = json.loads((world_copy / synth_world.version / "sample_data.json").read_text())
    fname = next(d["filename"] for d in nusc_sd if d["token"] == st.camera_tokens["CAM_FRONT"])
    img = world_copy / fname
    img.write_bytes(img.read_bytes()[:200])  # truncated JPEG
    cfg = load_config("tiny")
    out = tmp_path / "cache"
    s = run_preprocess(cfg, opts(world_copy, out, synth_world.version, cache_images=True))
    assert s.samples_skipped == 1
    m = cache.read_manifest(out)
    assert len(m["skipped"]) == 1 and m["skipped"][0]["sample_token"] == st.token
    assert Path(fname).name in m["skipped"][0]["reason"]
    r = cache.SceneReader(cache.scene_file(out, sc.name))
    assert r.arrays["valid"].tolist() == [k != 3 for k in range(len(sc.samples))]
    ds = SequenceDataset(out, cfg, "val")
    R, F = cfg.time.receptive_field, cfg.future_frames(False)
    assert [ds.scenes[si].attrs["scene_name"] for si, _ in ds.windows] == [sc.name] * len(ds.windows)
    presents = [p for _, p in ds.windows]
    assert all(not (p - R + 1 <= 3 <= p + F) for p in presents) and presents
    assert all(res.ok for res in cache.check_cache(out))


def test_missing_map_expansion_names_the_file(synth_world, world_copy, tmp_path):
    sc = val_scene(synth_world)
    (world_copy / "maps" / "expansion" / f"{sc.location}.json").unlink()
    with pytest.raises(UserError, match=f"{sc.location}.json.*maps/expansion"):
        run_preprocess(load_config("tiny"), opts(world_copy, tmp_path / "c", synth_world.version))
    r = cli(
        "preprocess",
        "--dataroot",
        str(world_copy),
        "--version",
        synth_world.version,
        "--out",
        str(tmp_path / "c2"),
        "--config",
        "tiny",
        "--splits",
        "val",
        "--no-progress",
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and f"{sc.location}.json" in r.stderr


def test_missing_can_bus_falls_back_to_poses(synth_world, world_copy, tmp_path, caplog):
    shutil.rmtree(world_copy / "can_bus")
    out = tmp_path / "cache"
    with caplog.at_level(logging.WARNING):
        s = run_preprocess(load_config("tiny"), opts(world_copy, out, synth_world.version))
    warns = [r for r in caplog.records if "CAN bus" in r.getMessage()]
    assert len(warns) == 1
    assert s.speed_sources == {"ego_pose": 1}
    sc = val_scene(synth_world)
    r = cache.SceneReader(cache.scene_file(out, sc.name))
    assert r.attrs["speed_source"] == "ego_pose"
    # central differences of the poses against the world's own speed, inside the scene
    times = np.array([x.time for x in sc.samples])
    truth = sc.world.ego_state(times)["speed"]
    np.testing.assert_allclose(r.arrays["speed"][1:-1], truth[1:-1], atol=0.3 + 0.1 * truth[1:-1].max())


def test_can_bus_speed_matches_truth(synth_cache):
    sc = next(s for s in synth_cache.world.scenes if s.split == "val")
    r = cache.SceneReader(cache.scene_file(synth_cache.cache_dir, sc.name))
    assert r.attrs["speed_source"] == "can_bus"
    st = sc.world.ego_state(np.array([x.time for x in sc.samples]))
    np.testing.assert_allclose(r.arrays["speed"], st["speed"], atol=0.05)
    moving = st["speed"] > 1.0
    np.testing.assert_allclose(r.arrays["curvature"][moving], st["curvature"][moving], atol=0.01)


def test_unknown_split_and_bad_arguments(synth_world, tmp_path):
    r = cli(
        "preprocess",
        "--dataroot",
        str(synth_world.dataroot),
        "--version",
        synth_world.version,
        "--out",
        str(tmp_path / "c"),
        "--splits",
        "trian",
        "--no-progress",
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "trian" in r.stderr
    with pytest.raises(UserError, match="does not exist"):
        run_preprocess(load_config("tiny"), opts(tmp_path / "nowhere", tmp_path / "c", "v1.0-mini"))
    with pytest.raises(UserError, match="v1.0-trainval"):
        run_preprocess(load_config("tiny"), opts(synth_world.dataroot, tmp_path / "c", "v1.0-trainval"))
    with pytest.raises(UserError, match="shard"):
        parse_shard("3/2")
    assert parse_shard("1/3") == (1, 3)


def test_check_reports_truncated_file(synth_cache, tmp_path):
    c = tmp_path / "cache"
    shutil.copytree(synth_cache.cache_dir, c)
    r = cli("preprocess", "--check", str(c))
    assert r.returncode == 0 and "4/4 files ok" in r.stdout
    victim = sorted(c.glob("*.h5"))[1]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) * 2 // 3])
    r = cli("preprocess", "--check", str(c))
    assert r.returncode != 0
    assert f"FAIL {victim.name}" in r.stdout and "3/4 files ok" in r.stdout
    assert len(r.stderr.strip().splitlines()) == 1


def test_shards_partition_the_scenes(synth_cache, tmp_path):
    world = synth_cache.synth
    cfg = load_config("tiny")
    names = []
    for k in range(2):
        out = tmp_path / f"s{k}"
        run_preprocess(
            cfg,
            PreprocessOptions(
                dataroot=str(world.dataroot),
                version=world.version,
                out=str(out),
                splits=("train", "val"),
                shard=(k, 2),
                progress=False,
                cache_images=True,
            ),
        )
        names.append({p.name for p in out.glob("*.h5")})
    assert not (names[0] & names[1]) and names[0] | names[1] == {
        p.name for p in synth_cache.cache_dir.glob("*.h5")
    }
    # shard output equals the single run's files
    for p in (tmp_path / "s0").glob("*.h5"):
        assert cache.hash_scene(p) == cache.hash_scene(synth_cache.cache_dir / p.name)
