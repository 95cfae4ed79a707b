"""One source for every default: an operator's settings are built from the run's config sections alone."""
from __future__ import annotations

import dataclasses

import pytest

from tamaththul3d.operators import OPERATORS, operator_class
from tamaththul3d.operators.fit.camera import DEFAULT_CAMERA
from tamaththul3d.workflow.config import Config


def _settings(name: str):
    """The settings object operator `name` builds from Config(), or None where it reads its section directly."""
    return getattr(operator_class(name).from_run_config(Config()), "settings", None)


#: The operators that turn their config sections into a settings object (the others read the section itself, so
#: they hold no second copy of a default).
WITH_SETTINGS = [name for name in sorted(OPERATORS) if _settings(name) is not None]


def test_the_fitting_operators_build_settings():
    assert {"refine", "smooth"} <= set(WITH_SETTINGS)


@pytest.mark.parametrize("name", WITH_SETTINGS)
def test_settings_have_no_defaults_of_their_own(name):
    # A settings object built from Config() equals the one its class builds from the sections' defaults, and none
    # of its fields has a default that could disagree with the config's.
    settings = _settings(name)
    own = [f.name for f in dataclasses.fields(settings)
           if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING]
    assert not own, f"{type(settings).__name__} has defaults of its own: {own}"
    assert settings == type(settings).from_config()


def test_the_camera_default_is_the_body_sections():
    config = Config()
    assert config.body.camera == DEFAULT_CAMERA
    for name in ("refine", "smooth"):
        assert operator_class(name).from_run_config(config).settings.camera == config.body.camera


def test_an_overridden_section_reaches_the_settings():
    config = Config()
    smooth = dataclasses.replace(config.smooth, hand_noise_adaptive=False, image_pass_temporal_scale=0.5)
    refine = dataclasses.replace(config.refine, joints="shoulders")
    body = dataclasses.replace(config.body, camera="weak_perspective")
    run = dataclasses.replace(config, smooth=smooth, refine=refine, body=body)
    s = operator_class("smooth").from_run_config(run).settings
    assert (s.hand_noise_adaptive, s.image_pass_temporal_scale, s.full_hand_targets, s.camera) == (
        False, 0.5, False, "weak_perspective")
    r = operator_class("refine").from_run_config(run).settings
    assert (r.joints, r.camera) == ("shoulders", "weak_perspective")


def test_the_operator_contexts_defaults_are_the_runs():
    from tamaththul3d.operators.base import OperatorContext
    assert OperatorContext() == OperatorContext.of(Config())
