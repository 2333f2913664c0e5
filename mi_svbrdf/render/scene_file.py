"""Mitsuba scene XML files: the files a scene reads, its ``<default>`` entries, and loading it
with errors that name the file."""
from __future__ import annotations

import os
from pathlib import Path


class SceneError(ValueError):
    """A scene XML Mitsuba's parser refused; the message names the file."""


def scene_files(path, params: dict | None = None, _seen=None) -> list:
    """Every file a scene XML names that exists: ``<string value=...>`` resolved against the
    XML's folder, with its ``$name`` references filled in from the scene's ``<default>`` entries
    and ``params`` (``render-scene --param``, which override them), and every ``<include>``d
    file, with the files it names in turn: the inputs a render of the scene reads."""
    import re
    import xml.etree.ElementTree as ET
    path = Path(path)
    seen = set() if _seen is None else _seen
    key = os.path.realpath(path)
    if key in seen:
        return []
    seen.add(key)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return []
    values = {**{el.get("name"): el.get("value") or "" for el in root.iter("default") if el.get("name")},
              **{str(k): str(v) for k, v in (params or {}).items()}}
    fill = lambda v: re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: values.get(m.group(1) or m.group(2), m.group(0)), v)
    found = []
    for el in root.iter():
        v = el.get("filename") if el.tag == "include" else (el.get("value") if el.tag == "string" else None)
        if not v:
            continue
        v = fill(v)
        if "$" in v:                                   # a reference nothing fills: Mitsuba refuses it
            continue
        p = Path(v) if os.path.isabs(v) else path.parent / v
        if p.is_file():
            found.append(p)
            if el.tag == "include":
                found += scene_files(p, values, seen)     # the including scene's values apply
    return found


def scene_defaults(path) -> dict:
    """The ``<default name=... value=...>`` entries of a scene XML (``{}`` when unreadable)."""
    import xml.etree.ElementTree as ET
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return {}
    return {el.get("name"): el.get("value") for el in root.findall("default") if el.get("name")}


def load_scene_file(mi, path, **params):
    """``mi.load_file`` whose errors name the file (Mitsuba's parser message, first lines).

    A result's ``scene.xml`` of a non-square camera names its film height ``res_h``: with
    ``res`` given and ``res_h`` not, the height follows ``res`` keeping the aspect ratio."""
    if "res" in params and "res_h" not in params:
        d = scene_defaults(path)
        try:
            w, h, r = int(d["res"]), int(d["res_h"]), int(params["res"])
        except (KeyError, TypeError, ValueError):
            pass
        else:
            params["res_h"] = str(max(1, round(r * h / w)))
    try:
        scene = mi.load_file(str(path), **params)
    except Exception as e:
        raise SceneError(f"{path}: cannot load the scene: {plugin_message(e)}") from None
    for sensor in scene.sensors():
        size = [int(x) for x in sensor.film().size()]
        given = ", ".join(f"{k}={v}" for k, v in params.items() if k in ("res", "res_h")) or "its defaults"
        if min(size) < 1:
            raise SceneError(f"{path}: the film is {size[0]}x{size[1]} pixels ({given}); give a resolution "
                             ">= 1 (--param res=N)")
        if size[0] * size[1] > FILM_MAX_PIXELS:
            raise SceneError(f"{path}: the film is {size[0]}x{size[1]} pixels ({given}), more than the "
                             f"{FILM_MAX_SIDE}x{FILM_MAX_SIDE} a render may have; give a smaller resolution "
                             "(--param res=N)")
    return scene


#: The largest film a scene file may have, as a square's side: 8192 is the largest ``--res``
#: the commands take; a film beyond it (``--param res=20000`` writes a 1.5 GB EXR, a larger one
#: exhausts memory) is a typo, not a render.
FILM_MAX_SIDE = 8192
FILM_MAX_PIXELS = FILM_MAX_SIDE * FILM_MAX_SIDE


def plugin_message(e: BaseException) -> str:
    """One line for an error Mitsuba raised: a Python exception raised inside a plugin (e.g. a
    NaN map refused by the ``svbrdf`` BSDF) arrives with its traceback inside Mitsuba's message;
    only the message's head and the exception's last line are kept."""
    text = str(e)
    head, tb, rest = text.partition("Traceback (most recent call last):")
    if tb:
        lines = [x.strip() for x in rest.splitlines() if x.strip()]
        last = next((x for x in reversed(lines) if not x.startswith("File ")), "")
        text = f"{head.rstrip()} {last}"
    return " ".join(text.split())
