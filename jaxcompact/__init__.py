"""jaxcompact: a differentiable, vectorised DEM simulator for the dynamic compaction of
cohesive granular materials (sticky frictional spheres squeezed by six pressure-driven walls).

Usage::

    from jaxcompact import Scene
    from jaxcompact.simulation import Compaction

    scene = Scene.from_dict({"n_particles": 100, "max_steps": 2000, "seed": 3})
    result = Compaction(scene).run()
    print(result.scalars["void_ratio"], result.scalars["Z"])

The main pieces:

* ``Scene`` / ``load_scene(path, overrides)``: a validated scene (TOML keys in physical
  units; ``docs/scenes.md`` lists them).  Bad values raise ``SceneError``, bad files and
  options ``InputError``.
* ``jaxcompact.simulation.Compaction``: one run; ``run()`` returns a ``Result`` with
  ``scalars``, ``series``, ``profile`` and ``final``.
* ``jaxcompact.sweep``: campaigns from sweep files (``load_sweep``, ``run_campaign``);
  ``jaxcompact.batch.Batch`` runs many scenes as one vmapped program.
* ``jaxcompact.store``: HDF5 files (``save_results``, ``read_runs``).
* ``jaxcompact.scaling.analyse``: the joint fit of a campaign; ``jaxcompact.figures`` and
  ``jaxcompact.export`` draw and export it; ``jaxcompact.sensitivity`` differentiates a run.

The command line, ``jaxcompact run | show | sweep | merge | fit | figures | export |
sensitivity``, does the same from a shell (``jaxcompact --help``).  Importing the package
is cheap; JAX and jax-md load only where a simulation or a fit runs.
"""

from .scene import InputError as InputError
from .scene import Scene, load_scene
from .scene import SceneError as SceneError

__version__ = "0.1.0"
#: The names ``help(jaxcompact)`` documents; the error classes are importable too.
__all__ = ["Scene", "load_scene", "__version__"]
