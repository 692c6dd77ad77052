"""Shared test settings: where ../shared/data is, and whether its absence fails or skips."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VESSELHEX_DATA", ROOT.parent / "shared" / "data"))
REQUIRE_DATA = os.environ.get("VESSELHEX_REQUIRE_DATA", "") not in ("", "0")


def data_path(*parts: str) -> Path:
    """Path inside the shared data folder; skips (or fails under CI) when it is missing."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        msg = f"shared data not found: {p} (set VESSELHEX_DATA)"
        if REQUIRE_DATA:
            pytest.fail(msg)
        pytest.skip(msg)
    return p


@pytest.fixture
def shared_data():
    return data_path


@pytest.fixture(scope="module")
def gmsh_api():
    """The gmsh Python API, initialised once per test module (an outside oracle)."""
    gmsh = pytest.importorskip("gmsh")
    started = not gmsh.isInitialized()
    if started:
        gmsh.initialize(["-nopopup"])
    gmsh.option.setNumber("General.Terminal", 0)
    yield gmsh
    if started:
        gmsh.finalize()
