"""The N problems of a campaign, drawn from its seed: trial ``i``'s draws depend on the seed and ``i`` only, so
trial 3 of a 10-trial campaign is trial 3 of a 100-trial one (``--resume`` may extend)."""
from __future__ import annotations

from typing import Any

import numpy as np

from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.realism import KEYS, Realism, stream

from .config import DEFAULT_SPREAD, CampaignConfig


def trial_seed(seed: int, index: int) -> int:
    """Trial ``index``'s own seed (of every random source of its run): from the campaign seed and the index."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0] & 0x7FFFFFFF)


def _num(v: float) -> str:
    """A drawn value as the text a trial's argv carries: 4 significant digits, and exactly that value is used."""
    return f"{v:.4g}"


def draw_imperfections(realism: str, perturb: tuple[str, ...] | list[str], seed: int,
                       spread: float = DEFAULT_SPREAD) -> dict[str, float]:
    """The trial's ``--perturb`` values: every key whose centre (the profile's value, or ``--perturb``'s) is not
    the ideal world's ``d`` is drawn as ``d + (centre - d) * U(1 - spread, 1 + spread)``, rounded to 4
    significant digits and clipped to the key's range; a key the user set to its ideal value stays there. Each
    key has its own stream of the trial's seed (adding a key never changes another's draw)."""
    centre = Realism.build(realism, list(perturb)).values
    user = Realism.build("ideal", list(perturb)).overrides
    out: dict[str, float] = {}
    for key, spec in KEYS.items():
        c = centre[key]
        if c == spec.default:
            if key in user:
                out[key] = c
            continue
        u = float(stream(seed, f"campaign/{key}").uniform(1.0 - spread, 1.0 + spread))
        v = float(_num(spec.default + (c - spec.default) * u))
        out[key] = float(_num(min(spec.hi, max(spec.lo, v))))
    return out


def draw_trial(cfg: CampaignConfig, index: int) -> dict[str, Any]:
    """Trial ``index`` of the campaign: seed, start, goal (m, rounded to 10 um), goal rotation (row-major, exact
    as recorded), the drawn imperfections."""
    from scipy.spatial.transform import Rotation

    s = trial_seed(cfg.seed, index)
    rng = np.random.default_rng(s)
    half = DEFAULT_PARAMS.workspace_half

    def point() -> tuple[float, float]:
        return tuple(float(min(half, max(-half, round(float(v), 5)))) for v in rng.uniform(-half, half, 2))

    start, goal = point(), point()
    R = Rotation.random(random_state=rng).as_matrix()
    return {"trial": index, "seed": s, "start": list(start), "goal": list(goal),
            "goal_rotation": [float(v) for v in R.ravel()],
            "perturb": draw_imperfections(cfg.realism, cfg.perturb, s, cfg.spread)}
