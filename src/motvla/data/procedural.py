"""A procedural general-knowledge VQA set: CLEVR-like scenes of coloured shapes, generated locally.

The embedded default's general data (the role LLaVA-OV plays in the paper). Every sample is made from
``(seed, split, index)`` alone, so a set regenerates bit for bit and the train and validation splits
never share a scene. Questions ask about counts, colours, shapes and left/right relations with short
answers (``fast`` mode, decodable by the queries in one pass); "describe the scene" questions have
longer answers (``slow`` mode, generalist dialogue).
"""

from __future__ import annotations

import numpy as np

from motvla.core.errors import ConfigError
from motvla.data.formats import VQASample

COLORS = {
    "red": (200, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 80, 210),
    "yellow": (220, 200, 40),
    "purple": (140, 60, 180),
    "cyan": (40, 190, 200),
}
SHAPES = ("square", "circle", "triangle")
NUMBERS = ("zero", "one", "two", "three", "four", "five", "six")
SOURCE = "procedural_shapes"
SPLIT_SEED = {"train": 0, "val": 1, "test": 2}


def _render(objects: list[dict], size: int, rng: np.random.Generator) -> np.ndarray:
    from PIL import Image, ImageDraw

    base = int(rng.integers(110, 150))
    img = Image.new("RGB", (size, size), (base, base, base))
    d = ImageDraw.Draw(img)
    for o in objects:
        x, y, r = o["x"], o["y"], o["r"]
        c = COLORS[o["color"]]
        if o["shape"] == "square":
            d.rectangle([x - r, y - r, x + r, y + r], fill=c)
        elif o["shape"] == "circle":
            d.ellipse([x - r, y - r, x + r, y + r], fill=c)
        else:
            d.polygon([(x, y - r), (x - r, y + r), (x + r, y + r)], fill=c)
    return np.asarray(img)


def _scene(rng: np.random.Generator, size: int) -> list[dict]:
    n = int(rng.integers(2, 6))
    cols = np.sort(rng.choice(5, size=n, replace=False))  # distinct columns: left/right is unambiguous
    r = max(size // 14, 2)
    objs = []
    for c in cols:
        cell = size / 5
        x = int(cell * c + cell / 2 + rng.integers(-max(int(cell / 6), 1), max(int(cell / 6), 1) + 1))
        y = int(rng.integers(r + 2, size - r - 2))
        objs.append(
            {"x": x, "y": y, "r": r, "color": str(rng.choice(list(COLORS))), "shape": str(rng.choice(SHAPES))}
        )
    return objs


def _name(o: dict) -> str:
    return f"{o['color']} {o['shape']}"


def _list(words: list[str]) -> str:
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def _question(objs: list[dict], rng: np.random.Generator) -> tuple[str, str, str]:
    """(question, answer, mode) about the scene ``objs`` (sorted left to right)."""
    kind = rng.choice(
        ["count", "count_color", "color", "shape", "left_of", "leftmost", "rightmost", "describe"]
    )
    names = [_name(o) for o in objs]
    unique = [o for o in objs if names.count(_name(o)) == 1]
    if kind == "count":
        return "How many objects are there?", f"There are {NUMBERS[len(objs)]} objects.", "fast"
    if kind == "count_color":
        color = str(rng.choice(list(COLORS)))
        n = sum(o["color"] == color for o in objs)
        return f"How many {color} objects are there?", NUMBERS[n].capitalize() + ".", "fast"
    if kind == "color":
        shapes = [s for s in SHAPES if sum(o["shape"] == s for o in objs) == 1]
        if shapes:
            s = str(rng.choice(shapes))
            o = next(o for o in objs if o["shape"] == s)
            return f"What colour is the {s}?", f"The {s} is {o['color']}.", "fast"
    if kind == "shape":
        colors = [c for c in COLORS if sum(o["color"] == c for o in objs) == 1]
        if colors:
            c = str(rng.choice(colors))
            o = next(o for o in objs if o["color"] == c)
            return f"What shape is the {c} object?", f"It is a {o['shape']}.", "fast"
    if kind == "left_of" and len(unique) >= 2:
        i, j = sorted(rng.choice(len(unique), size=2, replace=False))
        a, b = unique[i], unique[j]
        if rng.random() < 0.5:
            a, b = b, a
        yes = a["x"] < b["x"]
        return (
            f"Is the {_name(a)} to the left of the {_name(b)}?",
            "Yes." if yes else "No, it is to the right.",
            "fast",
        )
    if kind == "leftmost":
        return "Which object is on the far left?", f"The {names[0]}.", "fast"
    if kind == "rightmost":
        return "Which object is on the far right?", f"The {names[-1]}.", "fast"
    described = _list([f"a {n}" for n in names])
    return (
        "Describe the scene in detail.",
        f"The image shows {NUMBERS[len(objs)]} objects on a grey table. From left to right there is {described}.",
        "slow",
    )


def procedural_sample(index: int, *, split: str = "train", seed: int = 0, image_size: int = 64) -> VQASample:
    """Sample ``index`` of the procedural set (a pure function of its arguments)."""
    if split not in SPLIT_SEED:
        raise ConfigError(f"split must be one of {list(SPLIT_SEED)}, got {split!r}")
    rng = np.random.default_rng([seed, SPLIT_SEED[split], index])
    objs = _scene(rng, image_size)
    img = _render(objs, image_size, rng)
    q, a, mode = _question(objs, rng)
    return VQASample(
        key=f"{SOURCE}-{split}-{index:08d}",
        prompt=q,
        answer=a,
        source=SOURCE,
        mode=mode,
        images=[img],
    )
