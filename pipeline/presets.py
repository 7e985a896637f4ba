"""Named presets: per-stage config overrides for a kind of capture (``svbrdf run --preset NAME``).

A preset is a dict of stage name -> {field: value}, applied over the stage configs' defaults;
options given explicitly (``--materials``, ``pipeline.reconstruct(fit=...)``) win over it. No
preset: the defaults, which choose for themselves where they can (``fit.projection = "auto"``
picks by the samples per lumitexel). docs/presets.md says what each preset is for and why;
``tests/test_configs.py`` checks that every name here is a field of its stage's config.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Preset:
    """One named preset."""

    summary: str
    """One line for ``svbrdf run --help``."""
    stages: dict = field(default_factory=dict)
    """Stage name -> {config field: value}."""


PRESETS: dict[str, Preset] = {
    "seed": Preset(
        "the paper's setup (Lensch et al. 2001): per-texel projection onto the cluster bases, "
        "plain NNLS, PFA, splitting by training error, saturated samples rejected, no coherent labels",
        {"lumitexels": {"keep_saturated": False},
         "fit": {"projection": "texture", "projection_radius": 0, "projection_ridge": 0.0,
                 "cluster_folds": 0, "coherent_labels": False, "revive_dead_lobes": False, "lobes": 1,
                 "shared_lobe_shape": False}}),
    "sparse": Preset(
        "a few samples per texel (~5-20 views, a point light each): the surface projection, "
        "lobes pooled over the surface (what the defaults choose below 16 samples per texel)",
        {"fit": {"projection": "surface"}}),
    "lightstage": Preset(
        "dense directional lights (a light stage: most texels see their highlight): the texture "
        "projection and PFA (what the defaults choose from 16 samples per texel)",
        {"fit": {"projection": "texture"}}),
}


def preset_overrides(name: str | None) -> dict[str, dict]:
    """The per-stage overrides of preset ``name`` (None: no overrides).

    Raises
    ------
    ValueError naming the unknown preset and the presets there are.
    """
    if name is None:
        return {}
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return {stage: dict(values) for stage, values in PRESETS[name].stages.items()}
