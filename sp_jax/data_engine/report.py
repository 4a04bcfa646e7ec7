"""The build report: every skipped record or object is counted under a named reason, never dropped silently."""

from __future__ import annotations

import collections
import json
from pathlib import Path

from sp_jax.errors import UserError

# The named reasons a build can skip something for (docs/data_formats.md explains each).
MASK_SIZE = "mask size differs from the image"
DEPTH_SIZE = "depth size differs from the image"
NO_DEPTH_UNDER_OBJECT = "no valid depth under an object"
INTRINSICS_FIELDS = "intrinsics file with missing or invalid fields"
POINTS_OUTSIDE = "JSON points outside the image"
NO_DEPTH_AT_POINT = "no valid depth at a target point"
UNREADABLE = "missing or unreadable file"
BAD_FIELD = "malformed record"
NO_QUERY = "no valid query could be made"
SPECIAL_TOKENS = "text with tokenizer control tokens"


class NothingValidError(UserError):
    """A build in which every input was skipped."""


class BuildReport:
    """Counts of what was kept and skipped (by reason), with the first few examples of each reason."""

    def __init__(self, examples_per_reason: int = 5):
        self.kept: collections.Counter[str] = collections.Counter()
        self.skipped: collections.Counter[str] = collections.Counter()
        self.examples: dict[str, list[str]] = collections.defaultdict(list)
        self._n_examples = examples_per_reason

    def keep(self, what: str, n: int = 1) -> None:
        self.kept[what] += n

    def skip(self, reason: str, where: str) -> None:
        self.skipped[reason] += 1
        if len(self.examples[reason]) < self._n_examples:
            self.examples[reason].append(where)

    def to_json(self) -> dict:
        return {"kept": dict(self.kept), "skipped": dict(self.skipped), "examples": dict(self.examples)}

    def write(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")

    def require(self, what: str) -> None:
        """Raise NothingValidError when nothing of `what` was kept, listing every skip reason."""
        if self.kept[what] == 0:
            reasons = "; ".join(f"{r}: {n} (e.g. {self.examples[r][0]})" for r, n in self.skipped.items())
            raise NothingValidError(f"no valid {what} remain after skipping — {reasons or 'the input is empty'}")

    def summary(self) -> str:
        lines = ["kept: " + ", ".join(f"{n} {w}" for w, n in self.kept.items())] if self.kept else ["kept: nothing"]
        lines += [f"skipped {n}: {r} (e.g. {self.examples[r][0]})" for r, n in self.skipped.items()]
        return "\n".join(lines)
