"""jaxcompact: a differentiable, vectorised DEM simulator for the dynamic compaction of
cohesive granular materials (sticky frictional spheres squeezed by six pressure-driven walls).

Importing the package is cheap; JAX and jax-md load only where a simulation runs.
"""

from .scene import InputError, Scene, SceneError, load_scene

__version__ = "0.1.0"
__all__ = ["InputError", "Scene", "SceneError", "load_scene", "__version__"]
