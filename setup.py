"""Build hook: ship the model data the code loads inside the wheel.

The package reads its base head, parts, expressions, measurement definitions and the vendored
MakeHuman rig from ``models/`` (tracked at the repository root, beside the Snakefile, so a clone
runs the workflow as is). A plain ``pip install .`` copies ``models/base/`` and
``models/vendor/makehuman/`` into the built package as ``pipeline/_models/``;
``pipeline.face.base_model.MODELS_DIR`` resolves to that copy when present and to the
repository's ``models/`` otherwise (clone, editable install). Everything else is in pyproject.toml.
"""
from pathlib import Path
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
SHIPPED = ("base", "vendor/makehuman")     # what the package loads at run time (see MODELS_DIR)


class build_py_with_models(build_py):
    """``build_py`` plus a copy of the shipped model folders into ``pipeline/_models``."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return                           # editable installs read the repository's models/
        target = Path(self.build_lib) / "pipeline" / "_models"
        for sub in SHIPPED:
            src = ROOT / "models" / sub
            if not src.is_dir():
                raise FileNotFoundError(f"{src}: model data missing, cannot build the package")
            shutil.copytree(src, target / sub, dirs_exist_ok=True)


setup(cmdclass={"build_py": build_py_with_models})
