"""Package discovery only; everything else is in pyproject.toml.

Every package under grf_audit/ is found, so a new subpackage needs no entry anywhere; cli/ and schemas/ are
installed under their own names (``grf_audit_cli``, ``grf_audit_schemas``, mapped in pyproject.toml).
"""

from setuptools import find_packages, setup

setup(packages=[*find_packages(include=["grf_audit", "grf_audit.*"]), "grf_audit_cli", "grf_audit_schemas"])
