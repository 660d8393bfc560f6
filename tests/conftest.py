"""Shared fixtures: the packaged model asset and small CPU models built from it (Warp device "cpu")."""

import pathlib

import pytest
import warp as wp

wp.config.quiet = True

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_MODEL = REPO.parent / "shared" / "model"


def load_script(name: str):
    """scripts/<name>.py loaded as a module (the scripts are not a package)."""
    import importlib.util

    module_spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def spec():
    from gaitwarp.sim.usd_asset import load_usd_asset

    return load_usd_asset()


@pytest.fixture(scope="session")
def source_spec():
    from gaitwarp.sim.source_xml import read_source_model

    return read_source_model(str(SHARED_MODEL / "skeleton_v11.xml"), str(SHARED_MODEL / "muscle_v6.xml"),
                             str(SHARED_MODEL / "condition_ranges.csv"))
