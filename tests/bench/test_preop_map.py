"""The pre-operative map every method plans on is cached on disk; the run that fills the cache
must plan on the map that later runs load (else the first benchmark on a machine gives other
records than the next)."""

import numpy as np


def test_a_cold_map_cache_gives_the_map_a_warm_one_loads(phantom, tmp_path, monkeypatch):
    from vp3d.cli import registry

    monkeypatch.setenv("VP3D_CACHE", str(tmp_path))
    monkeypatch.setattr(registry, "_MAPS", {})
    cold = registry.preop_map(phantom, "vp3d")
    assert len(list(tmp_path.glob("preop-map-*.json"))) == 1
    monkeypatch.setattr(registry, "_MAPS", {})
    warm = registry.preop_map(phantom, "vp3d")
    for name in ("points_mm", "parents", "radii_mm"):
        assert np.array_equal(getattr(cold, name), getattr(warm, name)), name
