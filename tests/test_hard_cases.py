"""The corners of the campaign grid at tiny N: bounded runs, no NaN, sane diagnostics."""

import itertools

import numpy as np
import pytest

from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction

N = 30
STEPS = 3000

ALL_CORNERS = [dict(sigma_c_mpa=c, sigma_e_mpa=e, pressure_mpa=p)
               for c, e, p in itertools.product((2e-3, 4e2), (5e2, 2e5), (0.01, 1.0))]
# sigma_c/sigma_e = 0.8 (an equilibrium overlap of 0.8 d) is refused before stepping.
CORNERS = [k for k in ALL_CORNERS if k["sigma_c_mpa"] / k["sigma_e_mpa"] < 0.5]
REFUSED = [k for k in ALL_CORNERS if k not in CORNERS]
EXTRA = [
    dict(sigma_c_mpa=1.0, sigma_e_mpa=1e4, pressure_mpa=0.1, alpha_n=0.01),
    dict(sigma_c_mpa=1.0, sigma_e_mpa=1e4, pressure_mpa=0.1, alpha_n=0.95),
    dict(sigma_c_mpa=1.0, sigma_e_mpa=1e4, pressure_mpa=0.1, friction=0.0),
]


def run(keys):
    # The walls these corners were measured with: adhesive, with the particles' friction,
    # m_w/m = 96.  With the default walls (non-adhesive, frictionless, 1.4 m at N = 30; also
    # with m_w/m = 96) the soft corner sigma_c/sigma_e = 0.8 outruns the widest skin at
    # p = 0.01 and 1 MPa and fails with that reason, as it did at N = 500 in the first
    # campaign; it is outside the rigid-particle range either way.
    # And the agitation they were measured with (p_0/57): at the default p_0 the soft
    # corner at N = 30 collapses past e = 0 (overlaps beyond the rigid range it is warned
    # about), which says nothing about the engine's sanity.
    walls = dict(wall_adhesion=True, wall_friction=keys.get("friction", 0.4),
                 wall_mass_rule="ratio", kinetic_pressure_mpa=0.01 / 57)
    scene = Scene.from_dict(dict(n_particles=N, seed=2, max_steps=STEPS, series_every=1000,
                                 **walls, **keys))
    return scene, Compaction(scene).run()


@pytest.mark.parametrize("keys", CORNERS + EXTRA, ids=lambda k: ",".join(
    f"{a}={b:g}" for a, b in k.items()))
def test_corner_runs_stay_finite_and_sane(keys):
    scene, result = run(keys)
    s = result.scalars
    assert s["status"] == "done", s["failure"]
    assert s["steps"] == STEPS or s["converged"]
    for key in ("void_ratio", "Z", "Z_plus", "Z_minus", "kinetic_energy_j", "elastic_energy_j"):
        assert np.isfinite(s[key]), key
    assert np.all(np.isfinite(result.final["positions"]))
    assert 0.0 < s["void_ratio"] < 3.0 * scene.initial_void_ratio
    assert 0.0 <= s["Z"] <= 14.0
    assert s["Z_plus"] + s["Z_minus"] == pytest.approx(s["Z"])
    soft = scene.sigma_c_mpa / scene.sigma_e_mpa > 0.05
    # Rigid scenes keep centres inside the box.  At sigma_c/sigma_e = 0.8 a lone sphere's
    # equilibrium wall overlap is 0.8 d (its centre 0.3 d past the plane), but the whole
    # collapsing cluster presses on the walls, and this corner was measured at 0.46-0.57 d
    # depending on the damping scheme (the cluster's collapse is chaotic).  A centre past
    # a plane by a whole d would mean the wall's push-back failed: that is the bound.
    pos, box = result.final["positions"], result.final["box_m"]
    margin = (1.0 if soft else 0.0) * scene.diameter_m
    assert np.all(pos > -margin) and np.all(pos < box + margin)
    # soft scenes are warned about, the others are not
    assert any("range of validity" in w for w in scene.warnings()) is soft


@pytest.mark.parametrize("keys", REFUSED, ids=lambda k: f"p={k['pressure_mpa']:g}")
def test_a_corner_past_the_model_is_refused_before_its_first_step(keys):
    from jaxcompact.scene import SceneError

    scene = Scene.from_dict(dict(n_particles=N, seed=2, max_steps=STEPS, **keys))
    assert "0.8 d" in scene.refusal()
    with pytest.raises(SceneError, match="half a diameter"):
        Compaction(scene)


def test_violent_soft_scene_widens_the_skin_and_narrows_it_once_calm():
    """At sigma_c/sigma_e = 0.24 adhesion snaps particles together faster than skin/2 per
    step; the run widens the skin (and says so) rather than fail or miss a contact, and goes
    back to its own skin once the collapse has passed, rather than crawl on a wide one."""
    scene, result = run(dict(sigma_c_mpa=118.0, sigma_e_mpa=500.0, pressure_mpa=0.01,
                             skin=0.02))
    s = result.scalars
    assert s["status"] == "done", s["failure"]
    assert s["skin_widenings"] > 0
    assert s["final_skin"] == scene.skin
    assert s["void_ratio"] < 0.8 * scene.initial_void_ratio  # it collapsed


def _collapsing(**keys):
    # sigma_c/sigma_e = 0.45 at p = 1 MPa: an adhesive collapse far outside the rigid range.
    scene = Scene.from_dict(dict(n_particles=N, seed=2, max_steps=4000, series_every=500,
                                 sigma_c_mpa=225.0, sigma_e_mpa=500.0, pressure_mpa=1.0,
                                 **keys))
    return Compaction(scene).run()


def test_a_run_that_outruns_the_widest_skin_fails_naming_its_step():
    # At dt_factor = 0.1 the collapse outruns even a 1.6 d skin after some 70 steps, inside
    # the first chunk (the message once said "at step 0").
    s = _collapsing(dt_factor=0.1).scalars
    assert s["status"] == "failed" and s["steps"] > 0
    assert f"at step {s['steps']} a particle moves more than skin/2" in s["failure"]
    assert np.isnan(s["void_ratio"]) and np.isnan(s["Z"]) and not s["converged"]


def test_a_run_past_the_kissing_number_stops_as_failed():
    # At dt_factor = 0.05 the same collapse keeps within the widest skin, and the packing
    # passes Z = 12 within its first chunk.
    result = _collapsing(dt_factor=0.05)
    s = result.scalars
    assert s["status"] == "failed" and s["steps"] < 4000
    assert f"at step {s['steps']} Z = " in s["failure"] and "kissing number" in s["failure"]
    assert result.series["Z"][-1] > 12 and np.all(result.series["Z"][:-1] <= 12)
