"""Shared simulator fixtures: one reduced robot model and one Executor per test session."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from planner.catalogue import load_catalogue
from sim.execute import Executor
from sim.kinematics import Kinematics
from sim.motions import load_motion_data


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return a session folder the reduced URDF is written into."""
    return tmp_path_factory.mktemp("robot_model")


@pytest.fixture(scope="session")
def kinematics(model_dir: Path) -> Iterator[Kinematics]:
    """Return one PyBullet client with the reduced TIAGo++ and the scene loaded."""
    kin = Kinematics.create(model_dir)
    yield kin
    kin.close()


@pytest.fixture(scope="session")
def executor(kinematics: Kinematics) -> Executor:
    """Return an Executor over the shipped motion data and catalogue."""
    return Executor(kinematics, load_motion_data(), load_catalogue())
