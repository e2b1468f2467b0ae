"""scripts/bootstrap.sh refuses a rustc older than the crate's ``rust-version`` with a
message saying what to do (its ``check_rustc`` alone runs here, against fake toolchains)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from conftest import REPO_ROOT

REPO = REPO_ROOT
BOOTSTRAP = REPO / "scripts" / "bootstrap.sh"


def rust_version() -> str:
    manifest = (REPO / "crates" / "dgfusion_core" / "Cargo.toml").read_text()
    return re.search(r'^rust-version = "([0-9.]+)"$', manifest, re.M).group(1)


def check_rustc(tmp_path: Path, version_line: str | None) -> subprocess.CompletedProcess:
    """Runs ``check_rustc`` with only a fake ``rustc`` (printing ``version_line``) on PATH."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("sed", "awk", "sort", "head", "printf"):
        if shutil.which(tool):
            (bin_dir / tool).symlink_to(shutil.which(tool))
    if version_line is not None:
        (bin_dir / "rustc").write_text(f"#!/bin/sh\necho '{version_line}'\n")
        (bin_dir / "rustc").chmod(0o755)
    function = re.search(r"^check_rustc\(\) \{\n.*?^\}\n", BOOTSTRAP.read_text(), re.M | re.S).group(0)
    script = f'repo="{REPO}"\n{function}check_rustc\n'
    return subprocess.run([shutil.which("bash"), "-c", script], env={"PATH": str(bin_dir)}, capture_output=True, text=True)


def test_the_crate_declares_the_version_its_avx512_kernels_need():
    # `#[target_feature(enable = "avx512f")]` is stable from Rust 1.89.
    assert tuple(map(int, rust_version().split("."))) >= (1, 89)
    assert "check_rustc\necho \"[bootstrap] building the Rust core" in BOOTSTRAP.read_text()


@pytest.mark.parametrize("line", ["rustc 1.88.0 (6b00bc388 2025-06-23)", "rustc 1.9.0 (old)", "rustc 1.80.1-nightly"])
def test_an_older_rustc_is_refused_with_what_to_do(tmp_path, line):
    result = check_rustc(tmp_path, line)
    assert result.returncode == 1
    version = line.split()[1]
    assert f"rustc {version} is older than the {rust_version()} that dgfusion_core needs" in result.stderr
    assert "rustup update stable" in result.stderr


@pytest.mark.parametrize("bump", [(0, 0), (0, 6), (1, 0)])
def test_the_declared_version_and_newer_pass(tmp_path, bump):
    major, minor = map(int, rust_version().split(".")[:2])
    version = f"{major + bump[0]}.{minor + bump[1]}.0"
    result = check_rustc(tmp_path, f"rustc {version} (abc 2026-01-01)")
    assert result.returncode == 0, result.stderr


def test_a_missing_rustc_says_where_to_get_one(tmp_path):
    result = check_rustc(tmp_path, None)
    assert result.returncode == 1 and "rustc not found: install Rust >=" in result.stderr and "rustup.rs" in result.stderr
