"""Language: rewritten instructions, from a deterministic built-in rewriter or given verbatim.

Kinds: ``synonym`` (verbs, prepositions, adjectives), ``reorder`` (clauses swapped, or the goal
phrase fronted), ``clause`` (an irrelevant clause added), ``verbose`` (a wordy polite wrapper),
``commonsense`` (objects named by what they are for). Level L applies the first L kinds of that
list together, so the rewrite moves further from the original as the level grows; ``kind`` applies
just one. ``text`` replaces the instruction outright (how LIBERO-Plus's own rewrites are used).

``sample`` cannot see the instruction (it is pure), so it draws a seed; ``instruction`` rewrites
with a generator from that seed: the same spec gives the same rewrite on any machine.
"""

from __future__ import annotations

import re

import numpy as np

from perturbations._util import fail, get_level
from perturbations.base import Perturbation

KINDS = ("synonym", "reorder", "clause", "verbose", "commonsense")
# Applied in this order whatever the level, so structure is read before words change.
ORDER = ("reorder", "commonsense", "synonym", "clause", "verbose")

SYNONYMS = {
    "pick up": ("grab", "lift", "take"), "place": ("put", "set", "position"),
    "put": ("place", "set", "move"), "close": ("shut",),
    "turn on": ("switch on",), "turn off": ("switch off",), "push": ("shove", "press"),
    "on top of": ("atop", "onto"), "into": ("inside",), "next to": ("beside",),
    "between": ("in between",), "black": ("dark",), "white": ("pale",),
}
COMMONSENSE = {
    "black bowl": "dark dish you would eat soup from", "bowl": "dish you would eat soup from",
    "plate": "flat dish food is served on", "ramekin": "small ceramic baking cup",
    "cabinet": "cupboard for storing things", "drawer": "sliding storage compartment",
    "stove": "appliance used for cooking", "microwave": "appliance that reheats food",
    "basket": "woven container", "mug": "cup for hot drinks", "wine bottle": "bottle of red drink",
    "wine rack": "rack that holds bottles", "ketchup": "red tomato condiment",
    "cream cheese": "soft spread for bagels", "butter": "yellow spread for toast",
    "alphabet soup": "canned soup with letters in it", "tomato sauce": "jar of pasta sauce",
    "milk": "dairy drink", "orange juice": "citrus drink", "chocolate pudding": "sweet dessert cup",
    "bbq sauce": "smoky barbecue condiment", "salad dressing": "bottle of dressing for greens",
    "moka pot": "stovetop coffee maker", "frying pan": "pan for frying eggs",
    "cookie box": "box of biscuits", "cookies": "box of biscuits", "book": "thing you read",
    "caddy": "small organiser", "cup": "drinking vessel", "tray": "flat carrier",
}
CLAUSES = (", while the radio plays softly in the background", ", even though it is sunny outside",
           ", and do not mind the clock on the wall", ", whatever the weather is doing today",
           ", while someone else is talking in the next room")
VERBOSE = (("here is what i need you to do, carefully and without rushing: ",
            ". please make sure everything else stays exactly where it is"),
           ("i would really appreciate your help with a small job. the job is this: ",
            ". do it as neatly as you possibly can"),
           ("when you are ready, and taking all the time you need, this is the task: ",
            ". let me know once it is completely done"))
VERBS = ("pick", "place", "put", "open", "close", "turn", "push", "stack", "move", "take", "grab")
PREPS = ("on top of", "into", "onto", "inside", "in", "on", "under", "to", "next to")


def _sub(text: str, table: dict, rng: np.random.Generator) -> str:
    keys = sorted(table, key=len, reverse=True)
    pat = re.compile(r"\b(" + "|".join(re.escape(k) for k in keys) + r")\b")

    def repl(m):
        v = table[m.group(1)]
        return v if isinstance(v, str) else v[int(rng.integers(len(v)))]

    return pat.sub(repl, text)


def _reorder(text: str, rng: np.random.Generator) -> str:
    verbs = "|".join(VERBS)
    m = re.match(rf"^(.*?\S) and ((?:{verbs})\b.*)$", text)
    if m:
        return f"{m.group(2)}, but first {m.group(1)}"
    preps = "|".join(re.escape(p) for p in PREPS)
    m = re.match(rf"^((?:{verbs})\b.*?) ((?:{preps}) the .*)$", text)
    if m:
        return f"{m.group(2)}, {m.group(1)}"
    m = re.match(rf"^((?:{verbs})(?: up| on| off)?) (.+)$", text)
    if m:
        return f"{m.group(2)}: {m.group(1)} it"
    return f"this is the task: {text}"


def rewrite(text: str, kinds, seed: int) -> str:
    rng = np.random.default_rng(seed)
    out = text.strip().lower().rstrip(".")
    for kind in ORDER:
        if kind not in kinds:
            continue
        before = out
        if kind == "reorder":
            out = _reorder(out, rng)
        elif kind == "commonsense":
            out = _sub(out, COMMONSENSE, rng)
            if out == before:
                out = f"using common sense about what each thing is for, {out}"
        elif kind == "synonym":
            out = _sub(out, SYNONYMS, rng)
            if out == before:
                out = f"please {out}"
        elif kind == "clause":
            out += CLAUSES[int(rng.integers(len(CLAUSES)))]
        elif kind == "verbose":
            pre, post = VERBOSE[int(rng.integers(len(VERBOSE)))]
            out = f"{pre}{out}{post}"
    return out


class LanguagePerturbation(Perturbation):
    """Rewritten instruction: built-in deterministic rewriter, or an explicit text."""

    name = "language"
    dimension = "language"
    visual_only = True
    params_schema = {"level": int, "kind": str, "text": str}

    def __init__(self, **params):
        super().__init__(**params)
        lvl = params.get("level")
        if isinstance(lvl, str) and lvl in KINDS:  # "level (1-5 or kind)"
            params = {**params, "kind": lvl}
            params.pop("level")
        self._kind = params.get("kind")
        if self._kind is not None and self._kind not in KINDS:
            fail(self, f"kind must be one of {', '.join(KINDS)}, got {self._kind!r}")
        explicit = self._kind is not None or "text" in params
        self._level = get_level(self, params, default=None if explicit else 3)
        self._text = params.get("text")
        if self._text is not None and (not isinstance(self._text, str) or not self._text.strip()):
            fail(self, f"text must be a non-empty string, got {self._text!r}")

    def sample(self, rng: np.random.Generator) -> dict:
        if self._text is not None:
            return {"level": self._level, "kind": "text", "text": self._text}
        kinds = [self._kind] if self._kind else list(KINDS[: self._level])
        return {"level": self._level, "kinds": kinds, "seed": int(rng.integers(2**31))}

    def instruction(self, text: str, realised: dict) -> str:
        if realised.get("kind") == "text":
            return realised["text"]
        return rewrite(text, realised["kinds"], realised["seed"])
