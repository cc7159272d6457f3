"""JSON Schemas of every file grf_audit reads or writes, and the message definitions of its own ROS types.

Installed as the package ``grf_audit_schemas`` so that the library can validate at run time.
"""

import json
from functools import cache
from importlib import resources
from typing import Any


@cache
def load(name: str) -> dict[str, Any]:
    """The JSON Schema ``<name>.schema.json`` shipped beside this file."""
    text = resources.files(__name__).joinpath(f"{name}.schema.json").read_text(encoding="utf-8")
    return json.loads(text)


def message_definition(type_name: str) -> str:
    """The ROS 2 .msg text of one of our own message types, e.g. ``grf_audit_msgs/msg/FootPressure``."""
    short = type_name.rsplit("/", 1)[-1]
    return resources.files(__name__).joinpath("msg", f"{short}.msg").read_text(encoding="utf-8")
