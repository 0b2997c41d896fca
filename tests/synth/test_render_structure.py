"""The split of the renderer: typed cast result, material table, names kept by xvo.synth.render."""

from __future__ import annotations

import numpy as np
import torch


def test_cast_returns_a_typed_result(busy_scene):
    from xvo.synth.geometry import INF, CastResult

    r = busy_scene.renderer
    c = r.cast(1)
    P, k = r.H * r.W, len(c.idx)
    assert isinstance(c, CastResult)
    assert c.t.shape == (P,) and c.t.dtype == torch.float32 and bool((c.t > 0).all())
    assert c.pid.shape == (P,) and c.pid.dtype == torch.int64 and int(c.pid.min()) >= -2
    assert bool(((c.pid == -2) == (c.t == INF)).all())  # sky exactly where nothing is hit
    assert c.d.shape == (P, 3) and c.o.shape == (3,)
    assert c.A.shape == (k, 3, 3) and c.ol.shape == (k, 3) and c.Tp.shape == (busy_scene.world.num_prims, 4, 4)
    assert set(c.pid[c.pid >= 0].tolist()) <= set(c.idx.tolist())
    # The candidates are sorted by primitive kind (one intersection batch per kind).
    kinds = busy_scene.world.prim_type[c.idx]
    assert (np.diff(kinds) >= 0).all()


def test_every_material_has_a_table_entry():
    from xvo.synth import world
    from xvo.synth.materials import _MAT_ORDER, MATERIALS
    from xvo.synth.world import M_SHIRT, M_TRUNK

    ids = {v for k, v in vars(world).items() if k.startswith("M_")}
    assert set(_MAT_ORDER) == ids
    # Shirt, trousers, pole and trunk are adjacent in the order and share one record.
    grouped = set(_MAT_ORDER[_MAT_ORDER.index(M_SHIRT):_MAT_ORDER.index(M_TRUNK) + 1])
    assert set(MATERIALS) == (ids - grouped) | {"cloth_wood_metal"}
    for m in MATERIALS.values():
        for v in m.colours.values():
            assert isinstance(v, float) or all(isinstance(x, float) for x in v)


def test_render_keeps_its_public_names():
    from xvo.synth import render

    for name in ("Look", "Frame", "Renderer", "NEAR", "FAR", "GROUND_FAR", "INF", "CastResult",
                 "_hit_box", "_hit_cylinder", "_hit_sphere", "_mod_exact", "_band", "_MAT_ORDER"):
        assert hasattr(render, name), name
    assert issubclass(render.Renderer, render.Caster)
