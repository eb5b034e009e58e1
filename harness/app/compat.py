"""Environment checks that turn confusing import failures into one-line errors.

The project's loaders live in a top-level package named `datasets`, which is also the name of the
Hugging Face PyPI package. With both installed, whichever comes first on sys.path wins and the other
fails later with an unrelated ImportError/AttributeError; `check_datasets_package` says so up front.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from harness.core.errors import HarnessError

# The directory that holds this project's top-level packages (harness/, datasets/, methods/): the
# repository root for an editable install, site-packages for a wheel. Our `datasets` lives beside `harness`.
PACKAGES_ROOT = Path(__file__).resolve().parents[2]


def _package_dir(module) -> Path | None:
    file = getattr(module, "__file__", None)
    if file:
        return Path(file).resolve().parent
    paths = list(getattr(module, "__path__", []) or [])  # namespace package: no __file__
    return Path(paths[0]).resolve() if paths else None


def check_datasets_package() -> None:
    """Raise HarnessError unless `import datasets` gives this project's datasets/ package."""
    try:
        module = importlib.import_module("datasets")
    except Exception as exc:  # noqa: BLE001 - a broken foreign `datasets` can raise anything on import
        raise HarnessError(
            f"cannot import pose-harness's datasets/ package ({type(exc).__name__}: {exc}); "
            "is another 'datasets' package installed? uninstall it or use a separate venv".replace("\n", " ")
        ) from None
    where = _package_dir(module)
    if where != PACKAGES_ROOT / "datasets":
        shown = getattr(module, "__file__", None) or where or "unknown location"
        raise HarnessError(
            f"the installed 'datasets' package ({shown}) shadows pose-harness's datasets/; "
            "uninstall it or use a separate venv"
        )
