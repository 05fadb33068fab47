"""jaxtraj: batch studies of the three-stage move of
"Three-Stage Tracking Control for the LED Wafer Transporting Robot", in JAX.

The public API is re-exported here; see ``README.md`` for the map from the
paper's sections to the modules.

The names load on first use (PEP 562), ``__version__`` too: ``import
jaxtraj`` does not import JAX, so that a command that only reads files
(``jaxtraj show``, ``list``, ``--help``) starts in a fraction of a second,
and a Ctrl-C while JAX loads meets the CLI's handler (one line), not the
import's traceback.
"""

import importlib as _importlib
import importlib.util  # noqa: F401  (_importlib.util)

#: the modules ``jaxtraj.NAME`` gives without an import of its own
_MODULES = ("bounds", "closed_loop", "ekf", "feedback", "gradient", "grid", "objective", "pid", "plant", "search",
            "status")
#: re-exported names -> the module that defines them
_NAMES = {
    **dict.fromkeys(("KNOTS", "SYMMETRIC", "OptResult", "Problem", "make_problem"), "objective"),
    **dict.fromkeys(("describe", "solve", "start_point"), "optimize"),
    **dict.fromkeys(("DEFAULT_SHAPE", "Knots", "Peaks", "Profile", "Sample", "cruise_velocity", "cubic", "evaluate",
                     "knots_of", "knots_status", "peak_acceleration", "peaks", "quintic", "split_knots",
                     "split_status", "three_stage", "three_stage_split", "trapezoid"), "profile"),
}

__all__ = ["__version__", *_MODULES, *_NAMES]


def _version() -> str:
    # importlib.metadata takes tens of milliseconds to import: read on first use, not by `import jaxtraj`
    # (the console script imports the package before its Ctrl-C guard, jaxtraj.console)
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxtraj")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0.0.0+unknown"


def __getattr__(name: str):
    if name == "__version__":
        value = globals()["__version__"] = _version()
        return value
    if name in _MODULES:
        return _importlib.import_module(f"jaxtraj.{name}")  # the import sets it as an attribute too
    if not name.startswith("_") and name not in _NAMES and _importlib.util.find_spec(f"jaxtraj.{name}"):
        # any other submodule (jaxtraj.optimize, jaxtraj.profile), as the eager imports had made them
        return _importlib.import_module(f"jaxtraj.{name}")
    if name in _NAMES:
        value = getattr(_importlib.import_module(f"jaxtraj.{_NAMES[name]}"), name)
        globals()[name] = value  # once: later uses are plain attribute reads
        return value
    raise AttributeError(f"module 'jaxtraj' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
