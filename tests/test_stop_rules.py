"""The stop rules on recorded samples, without a simulation: which stop counts."""

import numpy as np

from jaxcompact.scene import Scene
from jaxcompact.system import is_converged, stop_reason


def _samples(e, z=4.0, every=1000):
    return [{"step": k * every, "void_ratio": v, "Z": z} for k, v in enumerate(e)]


SCENE = Scene.from_dict({"n_particles": 10, "stationary_window": 10000, "max_steps": 200000})


def test_a_met_energy_test_with_e_still_swinging_does_not_stop_the_campaign_rule():
    # The main grid's sigma_c = 400, sigma_e = 2236, p = 0.05 run: e alternating 1.51 <-> 1.68.
    swinging = _samples([1.51, 1.68] * 8)
    assert stop_reason(SCENE, swinging, converged=True) is None
    settled = _samples([1.60] * 16)
    assert stop_reason(SCENE, settled, converged=True) == "energy"
    assert is_converged(SCENE, settled, "energy")


def test_an_energy_stop_shorter_than_the_window_is_not_converged():
    # The p = 1 run that stopped after 9030 steps: less than one window.
    short = _samples(np.linspace(0.70, 0.66, 10))
    energy = SCENE.replace(stop_rule="energy")
    assert stop_reason(energy, short, converged=True) == "energy"  # the rule stops it
    assert not is_converged(energy, short, "energy")              # and says so
    assert stop_reason(SCENE, short, converged=True) is None
