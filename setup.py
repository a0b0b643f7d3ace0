"""Package layout for setuptools; everything else is in pyproject.toml.

The shipped configuration files live in the top-level ``configs/`` folder (where a user of a
source checkout finds and edits them) and are installed as the package ``companion.configs``, so a
wheel carries them and :mod:`importlib.resources` finds them in either kind of install.
"""
from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["companion", "companion.*", "sim_bridge", "sim_bridge.*"]) + ["companion.configs"],
    package_dir={"companion.configs": "configs"},
    package_data={"companion.configs": ["*.yaml", "*/*.yaml", "*/*.npz", "*/*.md"]},
)
