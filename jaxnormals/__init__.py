"""jaxnormals: learned normal estimation for 3D point clouds in JAX/Flax."""

__version__ = "0.1.0"

# Loaded on first use so that `import jaxnormals` does not import JAX.
_LAZY = {"estimate_normals": "jaxnormals.predict", "load_default_model": "jaxnormals.inference",
         "orient_mst": "jaxnormals.orientation", "orient_towards": "jaxnormals.orientation"}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'jaxnormals' has no attribute {name!r}")
