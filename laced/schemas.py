"""JSON Schemas of the wire messages, generated from the Structs (one definition).

The repository keeps a copy in ``schemas/`` (``laced schemas --out schemas``); a test fails when
it drifts from the Structs. MCAP recordings embed the schemas generated here at run time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgspec

from laced import foxglove, messages

# Message types that go on the wire, by schema name.
WIRE_TYPES: dict[str, type] = {
    "laced.TrackFrame": messages.TrackFrame,
    "laced.PredictionFrame": messages.PredictionFrame,
    # daemon queryables and map events (laced serve)
    "laced.Status": messages.Status,
    "laced.MapSummary": messages.MapSummary,
    "laced.MapEvent": messages.MapEvent,
    # recorded for Foxglove (exact Foxglove schema name)
    "foxglove.SceneUpdate": foxglove.SceneUpdate,
}


def register(name: str, struct_type: type) -> None:
    WIRE_TYPES[name] = struct_type


def schema(struct_type: type) -> dict[str, Any]:
    s = msgspec.json.schema(struct_type)
    s["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return s


def self_contained(s: dict[str, Any], title: str) -> dict[str, Any]:
    """``s`` with every ``$ref`` replaced by its definition and every object given its
    ``properties`` (empty for a free-form one): the same schema in the form Foxglove's JSON
    Schema reader takes, which needs "type": "object" at the root and follows no ``$ref``
    (with msgspec's layout it refused the whole channel). Not for recursive types."""
    defs = s.get("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, list):
            return [inline(v) for v in node]
        if not isinstance(node, dict):
            return node
        if "$ref" in node:
            return inline(defs[node["$ref"].rsplit("/", 1)[-1]])
        out = {k: inline(v) for k, v in node.items() if k != "$defs"}
        if out.get("type") == "object":
            out.setdefault("properties", {})
        return out

    out = inline(s)
    out["title"] = title
    return out


def generate_one(name: str) -> dict[str, Any]:
    s = schema(WIRE_TYPES[name])
    # Foxglove reads the schemas of its own types (the 3D panel draws foxglove.SceneUpdate).
    return self_contained(s, name) if name.startswith("foxglove.") else s


def generate() -> dict[str, dict[str, Any]]:
    return {name: generate_one(name) for name in WIRE_TYPES}


def render(s: dict[str, Any]) -> str:
    return json.dumps(s, indent=2, sort_keys=True) + "\n"


def write(directory: str | Path) -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, s in generate().items():
        path = directory / f"{name}.schema.json"
        path.write_text(render(s))
        out.append(path)
    return out
