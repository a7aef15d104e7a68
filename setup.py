"""residual-bench: residual RL under hidden actuator drift (see DESIGN.md)."""

import os

from setuptools import find_packages, setup

HERE = os.path.dirname(os.path.abspath(__file__))

# The top-level data folders ship inside the installed package as
# residual_bench/_data/<name>, so a non-editable install finds them anywhere.
DATA = ("tasks", "agents", "leaderboard")


def _data_packages():
    pkgs, dirs, data = [], {}, {}
    for name in DATA:
        root = os.path.join(HERE, name)
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = [d for d in dirnames if not d.startswith((".", "__pycache__"))]
            rel = os.path.relpath(dirpath, HERE)
            pkg = "residual_bench._data." + ".".join(rel.split(os.sep))
            pkgs.append(pkg)
            dirs[pkg] = rel
            data[pkg] = [f for f in filenames if not f.endswith((".pyc",))]
    return pkgs, dirs, data


data_pkgs, data_dirs, data_files = _data_packages()

setup(
    name="residual-bench",
    version="0.1.0",
    description="Benchmark for residual RL under hidden actuator drift (dm_control, JAX)",
    python_requires=">=3.10",
    packages=find_packages(include=["residual_bench", "residual_bench.*"]) + ["residual_bench._data"] + data_pkgs,
    package_dir={"residual_bench._data": "residual_bench/_data", **data_dirs},
    package_data=data_files,
    include_package_data=False,
    install_requires=[
        # The numeric stack is pinned: a paired episode re-runs to the stored return only
        # on the stack (and CPU) it was made on -- a new MuJoCo or NumPy release changed
        # the shipped walker2d expert's clean return on seed 0 by 0.4% and a curve
        # episode by 137 return points (protocol/platform.py, DESIGN.md). Results record
        # these versions; moving a pin is a deliberate change, with re-measured results.
        "numpy==2.4.6",
        "dm-control==1.0.53",
        "mujoco==4.1.0",
        "dm-env>=1.6,<2",
        "dm-tree>=0.1.8",
        "gymnasium>=1.0,<2",
        "jax==0.10.2",
        "jaxlib==0.10.2",
        "flax==0.12.8",
        "optax==0.2.9",
        # tensorflow-probability 0.25.0 fails to import against current JAX; a
        # pinned nightly provides the same module and works (DESIGN.md).
        "tfp-nightly==0.26.0.dev20261128",
        "ray>=2.9",
        "matplotlib>=3.7",
        "tqdm>=4.60",
        "scipy>=1.10",
    ],
    extras_require={
        "test": ["pytest>=7", "pytest-xdist>=3", "gymnasium[mujoco]>=1.0,<2"],
    },
    entry_points={"console_scripts": ["residual-bench=residual_bench.cli:run"]},
)
