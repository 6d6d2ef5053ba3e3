"""Keeps docs/safety.md honest: the hazard log names real tests, every hazard is mitigated and verified (or
says plainly what is open), and the SBOM matches pyproject.toml and what is installed.

Fast and model-free: test modules are imported (as pytest would import them), never run.
"""

from __future__ import annotations

import importlib
import json
import re
import tomllib
from functools import cache
from importlib import metadata
from pathlib import Path
from types import ModuleType

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
SAFETY_MD = ROOT / "docs" / "safety.md"
SBOM = ROOT / "docs" / "sbom.cdx.json"
PYPROJECT = ROOT / "pyproject.toml"

#: The torch the project pins (pyproject.toml, scripts/bootstrap.sh).
PINNED_TORCH = "2.13.0"
#: Hazards the brief requires the log to cover, at least (H1..H16 in docs/safety.md).
MIN_HAZARDS = 16

NODE_ID = re.compile(r"`(tests/[\w/]+\.py)::([\w:]+)(\[[^`\]]*\])?`")
ROW = re.compile(r"^\|\s*(H\d+)\s*\|")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@cache
def hazard_rows() -> dict[str, dict[str, str]]:
    """Hazard id -> the row's cells by column name, from the first table whose rows start with H<n>."""
    lines = SAFETY_MD.read_text(encoding="utf-8").splitlines()
    header: list[str] | None = None
    rows: dict[str, dict[str, str]] = {}
    for i, line in enumerate(lines):
        m = ROW.match(line)
        if not m:
            continue
        if header is None:
            # The header is the line above the |---| separator above the first row.
            header = [c.strip().lower() for c in lines[i - 2].strip().strip("|").split("|")]
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        assert len(cells) == len(header), f"{m.group(1)}: {len(cells)} cells, the header has {len(header)}"
        assert m.group(1) not in rows, f"hazard id {m.group(1)} appears twice"
        rows[m.group(1)] = dict(zip(header, cells, strict=True))
    return rows


def _column(row: dict[str, str], prefix: str) -> str:
    [key] = [k for k in row if k.startswith(prefix)]
    return row[key]


def node_ids(text: str) -> list[tuple[str, str]]:
    """(path, name) of every test node id in ``text``; a parametrized id is reduced to its base name."""
    return [(m.group(1), m.group(2)) for m in NODE_ID.finditer(text)]


@cache
def import_test_module(path: str) -> ModuleType:
    """Import a test file by its path, as the package module pytest imports it as (tests/ has __init__.py)."""
    file = ROOT / path
    assert file.is_file(), f"{path} does not exist"
    return importlib.import_module(".".join(Path(path).with_suffix("").parts))


def test_the_hazard_log_has_every_required_hazard() -> None:
    rows = hazard_rows()
    ids = list(rows)
    assert len(ids) >= MIN_HAZARDS, ids
    assert ids == [f"H{i}" for i in range(1, len(ids) + 1)], "hazard ids must run H1, H2, ... in order"
    for row in rows.values():
        for column in ("hazard", "cause", "severity", "mitigation", "verified"):
            assert _column(row, column), f"{row}: empty {column!r}"


def test_every_named_test_node_exists() -> None:
    text = SAFETY_MD.read_text(encoding="utf-8")
    ids = node_ids(text)
    assert len(ids) > 50, "the hazard table should name its tests as pytest node ids"
    missing = []
    for path, name in sorted(set(ids)):
        obj: object = import_test_module(path)
        for part in name.split("::"):
            obj = getattr(obj, part, None)
            if obj is None:
                break
        if not (callable(obj) and name.split("::")[-1].startswith("test_")):
            missing.append(f"{path}::{name}")
    assert not missing, f"docs/safety.md names tests that do not exist: {missing}"


def test_every_hazard_has_a_mitigation_and_a_test_or_an_open_note() -> None:
    for hid, row in hazard_rows().items():
        mitigation = _column(row, "mitigation")
        # A mitigation names code (a module, class or function in backticks) before any "open:" note.
        assert re.search(r"`[A-Za-z_][\w.]*`", mitigation.split("open:", 1)[0]), f"{hid}: the mitigation names no code"
        verified = _column(row, "verified")
        assert node_ids(verified) or "open:" in verified, f"{hid}: no test and no 'open:' note"


@cache
def sbom() -> dict:
    return json.loads(SBOM.read_text(encoding="utf-8"))


@cache
def sbom_versions() -> dict[str, str]:
    return {_norm(c["name"]): c["version"] for c in sbom()["components"] if c.get("type") == "library"}


def test_the_sbom_is_cyclonedx_json() -> None:
    bom = sbom()
    assert bom["bomFormat"] == "CycloneDX"
    assert Version(bom["specVersion"]) >= Version("1.4")
    assert bom["metadata"]["component"]["name"] == "uspilot"
    components = bom["components"]
    assert len(components) > 50
    for c in components:
        assert c["name"] and c["version"] and c["purl"].startswith("pkg:pypi/"), c
    assert any(t.get("name") == "cyclonedx-py" for t in bom["metadata"]["tools"]["components"])


def test_the_sbom_lists_the_pinned_torch() -> None:
    version = sbom_versions().get("torch")
    assert version is not None, "torch is missing from docs/sbom.cdx.json"
    assert Version(version).public == PINNED_TORCH, version  # the CPU wheel is 2.13.0+cpu
    assert f"torch=={PINNED_TORCH}" in tomllib.loads(PYPROJECT.read_text())["project"]["dependencies"]


@pytest.mark.parametrize("dist", ["mujoco", "pin", "ruckig"])
def test_the_sbom_has_the_installed_robot_pc_versions(dist: str) -> None:
    assert sbom_versions().get(dist) == metadata.version(dist), \
        f"docs/sbom.cdx.json has {dist} {sbom_versions().get(dist)}, installed is {metadata.version(dist)}: regenerate it"


def test_the_sbom_is_not_older_than_the_dependency_list() -> None:
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    named = [*project["dependencies"], *project["optional-dependencies"]["dev"]]
    missing = [r for r in named if _norm(Requirement(r).name) not in sbom_versions()]
    assert not missing, (f"docs/sbom.cdx.json lacks {missing}: regenerate it (docs/safety.md, section 3)")


def test_the_component_table_matches_the_sbom() -> None:
    text = SAFETY_MD.read_text(encoding="utf-8").split("## 3.", 1)[1]
    rows = [(name, version) for name, version in
            re.findall(r"^\| ([a-z][\w.-]*)(?: \([^)]*\))? \| ([\w.+]+) \|", text, flags=re.MULTILINE)
            if (name, version) != ("component", "version")]  # the header
    assert len(rows) >= 10, rows
    wrong = {name: (version, sbom_versions().get(_norm(name))) for name, version in rows
             if sbom_versions().get(_norm(name)) != version}
    assert not wrong, f"docs/safety.md's component table disagrees with the SBOM (doc, sbom): {wrong}"
