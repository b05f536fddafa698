"""The base field's training entry point (:func:`codesign.base_field.train_base`): the ``[train]`` table reaches
:func:`codesign.optim.train.train_field`, and a depth prior on views without depth is refused as bad input."""

from __future__ import annotations

from dataclasses import fields

import pytest

from codesign.base_field import train_base
from codesign.config import config_from_dict
from codesign.errors import InputError
from codesign.scene import Scene
from tests._toy_scene import AABB, sphere_dataset


class _Stop(Exception):
    pass


def _scene(**train) -> Scene:
    cfg = config_from_dict({"train": {"steps": 5, "max_seconds": 0.0, **train}, "views": {"heldout_every": 4}})
    return Scene(cfg=cfg, mesh=None, aabb=AABB.clone(), mesh_path="", card_path=None)


@pytest.mark.parametrize("train", [{}, {"appearance_embedding": True, "depth_prior_weight": 2.5, "pixel_jitter": True}])
def test_the_train_table_reaches_train_field(train, monkeypatch):
    import codesign.optim.train as train_module

    seen = {}

    def fake(field, dataset, **settings):  # the settings' fields, flat
        seen.update({f.name: getattr(s, f.name) for s in settings.values() for f in fields(s)}, n=len(dataset))
        raise _Stop

    monkeypatch.setattr(train_module, "train_field", fake)
    with pytest.raises(_Stop):
        train_base(_scene(**train), None, quiet=True, views=sphere_dataset(n_views=8, res=8))
    assert seen["n"] == 6 and seen["steps"] == 5 and seen["max_seconds"] is None  # 2 of 8 views held out
    assert seen["appearance_embedding"] is train.get("appearance_embedding", False)
    assert seen["depth_prior_weight"] == train.get("depth_prior_weight", 0.0)
    assert seen["pixel_jitter"] is train.get("pixel_jitter", False)


def test_a_depth_prior_needs_views_with_depth():
    from dataclasses import replace

    views = replace(sphere_dataset(n_views=8, res=8), depths=None)
    with pytest.raises(InputError, match="train.depth_prior_weight > 0 needs views with depth maps"):
        train_base(_scene(depth_prior_weight=1.0), None, quiet=True, views=views)
