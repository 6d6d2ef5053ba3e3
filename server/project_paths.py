"""Relative data paths that work from any folder of a checkout (and from the Docker image's /app)."""

from __future__ import annotations

from pathlib import Path

#: The checkout (or image folder) this package lives in.
PROJECT_ROOT = Path(__file__).resolve().parents[1]


def resolve_project_path(path: Path) -> Path:
    """``path`` as given, or, when relative and absent here, under the project root, so commands and the
    service find the project's shipped data (``data/...``) whatever the working directory."""
    if path.is_absolute() or path.exists():
        return path
    beside = PROJECT_ROOT / path
    return beside if beside.exists() else path
