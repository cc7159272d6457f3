"""The package's exceptions. Every error a user can cause names the file, the item and what was expected."""

from __future__ import annotations

from pathlib import Path


class GrfAuditError(Exception):
    """Base of every error grf_audit raises on purpose. The CLI prints it as one line and exits with 2."""


class InputError(GrfAuditError):
    """A file the user gave us is missing, unreadable, malformed or lacks what the audit needs."""

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class ConfigError(InputError):
    """The robot configuration does not validate or does not match the URDF or the log."""


class MissingExtraError(GrfAuditError):
    """An optional dependency is absent; the message says which extra installs it."""

    def __init__(self, module: str, extra: str) -> None:
        hint = f"pip install 'grf-audit[{extra}]'"
        root = Path(__file__).resolve().parents[1]
        if (root / "pyproject.toml").is_file():  # run from a checkout, where the package has no index name
            hint = f"pip install -e '.[{extra}]' in {root} (an installed package: {hint})"
        super().__init__(f"{module} is not installed: {hint}")


class SimulationError(GrfAuditError):
    """The simulated robot could not walk the plan (it fell, or the physics diverged): no trial is written."""


class SolverError(GrfAuditError):
    """A QP could not be solved; carries the solver status."""
