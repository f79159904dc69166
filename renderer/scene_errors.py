"""How a scene's problems are said to its author: `SceneError` lists them as `field.path: message`,
`validation_problems` puts pydantic's errors in the scene's own terms, and `parse_json` says why a
text is not JSON instead of raising what json.loads raises."""
from __future__ import annotations

import json
import sys
from typing import Any

from pydantic import ValidationError


class SceneError(ValueError):
    """An invalid scene. `problems` is a list of (field path, message); str() lists them all."""

    def __init__(self, problems: list[tuple[str, str]]):
        self.problems = list(problems)
        lines = "\n".join(f"  {path}: {msg}" for path, msg in self.problems)
        super().__init__(f"invalid scene ({len(self.problems)} problem(s)):\n{lines}")


def validation_problems(exc: ValidationError, shape_types: tuple[str, ...],
                        env_types: tuple[str, ...]) -> list[tuple[str, str]]:
    """(field path, message) of each of a Scene's validation errors; shape_types and env_types:
    the tags of the shape and environment unions (renderer.scene's SHAPE_TYPES, ENV_TYPES)."""
    # the tags a shape's or the environment's "type" may take, for the message of one without it
    tags = {"shapes": shape_types + ("mesh_file",), "environment": env_types}
    return [(_loc_path(err["loc"], shape_types, env_types), _message(err, tags)) for err in exc.errors()]


def _loc_path(loc: tuple, shape_types: tuple[str, ...], env_types: tuple[str, ...]) -> str:
    """pydantic loc -> 'shapes.2.vertices.0.1', without the union tags pydantic inserts."""
    parts: list[str] = []
    for k, item in enumerate(loc):
        prev = loc[k - 1] if k else None
        if k >= 2 and loc[k - 2] == "shapes" and isinstance(prev, int) and item in shape_types:
            continue
        if prev == "environment" and item in env_types:
            continue
        if item == "[key]":  # pydantic's mark of a problem with the key before it, a name
            parts[-1] = f"{prev!r} (the name)"  # 'materials..[key]' for an empty name (session 35)
            continue
        parts.append(str(item))
    return ".".join(parts) or "(document)"


def _message(err: dict, tags: dict[str, tuple[str, ...]]) -> str:
    """A pydantic error's message as a scene's author reads it: a shape without "type" said
    "Unable to extract tag using discriminator 'type'" (a walk through the docs, session 35)."""
    if err["type"] == "union_tag_not_found":
        union = tags.get(str(err["loc"][0]))
        if union is not None:
            return f"give its \"type\": one of {', '.join(union)}"
    return err["msg"].removeprefix("Value error, ")


def parse_json(text: str | bytes) -> Any:
    """json.loads, or a SceneError saying why the text is not JSON. Beyond JSONDecodeError and
    UnicodeDecodeError, json.loads raises a bare ValueError for an integer of over 4300 digits
    and a RecursionError for nesting past the interpreter's depth: both came through the CLI as
    tracebacks (a bad-input sweep, session 33)."""
    try:
        return json.loads(text)
    except RecursionError:
        raise SceneError([("(document)", "not valid JSON: nested too deeply")]) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneError([("(document)", f"not valid JSON: {exc}")]) from None
    except ValueError:  # its own message ends in advice to the programmer (sys.set_int_max_str_digits)
        raise SceneError([("(document)", "not valid JSON: a number has more than "
                                         f"{sys.get_int_max_str_digits()} digits")]) from None
