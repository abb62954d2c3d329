"""What every stage script runs first: a python without the project's environment stops here, saying what to do.

Every stage script runs this file first when it runs as ``python stages/<x>.py`` (what dvc.yaml runs), by its
path (``-P`` / ``-I`` interpreters do not put the script's folder on ``sys.path``), before anything else is
imported; a stage imported as a module (``stages.<x>``, tests) skips it.
"""

try:
    import motionhint  # noqa: F401
except ModuleNotFoundError:
    raise SystemExit(f"error: {__import__('sys').executable} cannot import motionhint: activate the project's "
                     "environment first (`. .venv/bin/activate`, see README.md), then `dvc checkout` restores the "
                     "outputs DVC removed before running this stage") from None
