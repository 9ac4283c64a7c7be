"""The ``[render]`` look keys: their choices are the renderer's, a bad one is named, and they reach the stage."""

from __future__ import annotations

import dataclasses

import pytest


def test_render_choices_are_the_renderers():
    import render
    from mechanical.settings import range_of
    from ocusim.config import RenderConfig

    assert set(range_of(RenderConfig, "viewing").choices) == set(render.VIEWING_SYSTEMS)
    assert set(range_of(RenderConfig, "light_pipe").choices) == set(render.LIGHT_PIPES)
    assert set(range_of(RenderConfig, "ilm_stain").choices) == {"", *(k for k in render.ILM_STAINS if k is not None)}
    from render.stereo import SHADOW_TAPS

    assert set(range_of(RenderConfig, "shadow_taps").choices) == {0, *SHADOW_TAPS}  # 0: by renderer


def test_render_look_reaches_the_stage(tmp_path):
    from mechanical.rig import default_rig
    from ocusim.config import Config, apply
    from ocusim.modes.vitrectomy import look
    from ocusim.stages.render import RenderStage

    config = apply(Config(), {"render": {"viewing": "wide", "light_pipe": "wide", "chandelier": True,
                                         "ilm_stain": "bbg", "depth_of_field": True, "shadow_taps": 16}}, "test")
    stage = RenderStage(default_rig(), tmp_path, **look(config.render))
    assert stage.look == {"viewing": "wide", "light_pipe": "wide", "chandelier": True, "depth_of_field": True,
                          "stain_vitreous": True, "ilm_stain": "bbg", "msaa_samples": 0, "shadow_taps": 16}
    assert look(Config().render)["shadow_taps"] is None  # 0: the renderer's choice
    assert dataclasses.replace(config.render, ilm_stain="").ilm_stain == ""


@pytest.mark.parametrize("key,value", [("viewing", "fisheye"), ("ilm_stain", "trypan"), ("msaa_samples", 64),
                                       ("shadow_taps", 12)])
def test_render_look_bad_values_named(key, value):
    from ocusim.config import Config, apply
    from ocusim.errors import ConfigError

    with pytest.raises(ConfigError, match=key):
        apply(Config(), {"render": {key: value}}, "test")
