"""Session fixture building the cache of the small synthetic world (owned by the preprocess code).

``synth_cache``: the ``synth_world`` preprocessed with the ``tiny`` config, images cached, in this process
(no workers, so it stays cheap on 2 cores) -> object with ``.cache_dir``, ``.cfg``, ``.world`` (the synthetic world's truth, a WorldSummary),
``.synth`` (the ``synth_world`` fixture itself) and ``.summary`` (the preprocess Summary).
"""

from types import SimpleNamespace

import pytest


@pytest.fixture(scope="session")
def synth_cache(synth_world, tmp_path_factory):
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from stp3.config import load_config

    cfg = load_config("tiny")
    out = tmp_path_factory.mktemp("synth_cache")
    summary = run_preprocess(
        cfg,
        PreprocessOptions(
            dataroot=str(synth_world.dataroot),
            version=synth_world.version,
            out=str(out),
            splits=("train", "val"),
            cache_images=True,
            progress=False,
        ),
    )
    return SimpleNamespace(
        cache_dir=out,
        cfg=cfg,
        world=getattr(synth_world, "summary", synth_world),
        synth=synth_world,
        summary=summary,
    )
