"""renderer.warmup: the tiny job a worker renders before its first task."""
import numpy as np

from renderer.warmup import warm_up


def test_warm_up_renders_both_light_transport_settings():
    out = warm_up()
    assert out["seconds"] > 0
    assert len(out["images"]) == 2  # with and without next-event estimation
    for img in out["images"]:
        assert img.shape == (4, 4, 3)
        assert np.all(np.isfinite(img))
        # every pixel sees the lit floor or the constant 0.2 sky: nothing may come out black
        assert np.all(img.mean(axis=2) > 0.01)
