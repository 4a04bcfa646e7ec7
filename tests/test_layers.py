"""The import graph: no circle, and every import points down the layers of docs/architecture.md.

Reads the sources (ast), so nothing is imported. Function-local imports count for the layer order too (moving an
import into a function does not make an upward dependency go away); only module-level imports can form a circle at
import time, and those are checked for circles.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Source folder -> installed package (pyproject's package-dir).
PACKAGES = {"sp_jax": "sp_jax", "models": "sp_jax.models", "input_pipeline": "sp_jax.input_pipeline"}
PACKAGES["configs"] = "sp_jax.configs"

# Lowest first. A module may import its own layer and the layers below it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "leaves",
        (
            "sp_jax.errors",
            "sp_jax.files",
            "sp_jax.image_files",
            "sp_jax.geometry",
            "sp_jax.points",
            "sp_jax.depth",
            "sp_jax.tokenizer",
            "sp_jax.eval.bench",
        ),
    ),
    ("models", ("sp_jax.models", "sp_jax.configs")),
    (
        "pipeline",
        ("sp_jax.input_pipeline", "sp_jax.sharding", "sp_jax.generate", "sp_jax.hf.checkpoint", "sp_jax.hf.torch_"),
    ),
    ("inference", ("sp_jax.sampler",)),
    ("train / eval", ("sp_jax.train", "sp_jax.eval", "sp_jax.data_engine", "sp_jax.hf")),
    ("cli", ("sp_jax.cli", "sp_jax.demo", "sp_jax.predict", ".cli")),
)
# Peers within a layer that must not depend on each other; evaluation may read the training objective
# (`sp_jax.train.loss`: the teacher-forced answer loss of the image-dependence check), nothing else of training.
SEPARATE = (("sp_jax.train", "sp_jax.eval"), ("sp_jax.eval", "sp_jax.train"), ("sp_jax.data_engine", "sp_jax.train"))
SHARED_WITH_PEERS = ("sp_jax.train.loss",)
# The one import that runs from a lower layer up (docs/architecture.md says why).
ALLOWED_UPWARD: set[tuple[str, str]] = set()


def module_files() -> dict[str, Path]:
    out = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            out[name] = path
    return out


def imports(path: Path, name: str, modules: set[str]) -> tuple[set[str], set[str]]:
    """(module-level imports, all imports) of sp_jax modules in `path`, resolved to the modules they load."""
    tree = ast.parse(path.read_text())
    is_package = path.name == "__init__.py"
    top_level_nodes = {id(n) for n in tree.body}
    type_checking = {
        id(sub)
        for n in ast.walk(tree)
        if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test)
        for sub in ast.walk(n)
    }
    top, everything = set(), set()
    for node in ast.walk(tree):
        if id(node) in type_checking:
            continue
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_package else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        for t in targets:
            if t.startswith("sp_jax") and t != name:
                while t not in modules and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in modules and t != "sp_jax":
                    everything.add(t)
                    if id(node) in top_level_nodes:
                        top.add(t)
    return top, everything


def layer_of(module: str) -> int:
    """The layer of the most specific entry naming `module` (a prefix, or a suffix like `.cli`; suffixes win)."""
    found = [(len(p) if module.startswith(p) else 1000, i) for i, (_, ps) in enumerate(LAYERS) for p in ps]
    found = [(n, i) for (n, i), p in zip(found, (p for _, ps in LAYERS for p in ps), strict=True)
             if module.startswith(p) or module.endswith(p)]  # fmt: skip
    assert found, f"{module}: in no layer of LAYERS (add it where it belongs)"
    return max(found)[1]


def graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    files = module_files()
    top, everything = {}, {}
    for name, path in files.items():
        top[name], everything[name] = imports(path, name, set(files))
    return top, everything


def test_no_import_circle():
    top, _ = graph()
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(top[m]):
            if state.get(n) == 1:
                raise AssertionError("import circle: " + " -> ".join([*stack[stack.index(n) :], n]))
            if n not in state:
                visit(n, [*stack, n])
        state[m] = 2

    for m in sorted(top):
        if m not in state:
            visit(m, [m])


def test_imports_point_down_the_layers():
    _, everything = graph()
    upward, crossing = [], []
    for m, targets in sorted(everything.items()):
        for t in sorted(targets):
            if t.startswith(m + ".") or m.startswith(t + "."):
                continue  # a package and its own modules
            if layer_of(t) > layer_of(m) and (m, t) not in ALLOWED_UPWARD:
                upward.append(f"{m} ({LAYERS[layer_of(m)][0]}) -> {t} ({LAYERS[layer_of(t)][0]})")
            if layer_of(m) < len(LAYERS) - 1:
                if t not in SHARED_WITH_PEERS:
                    crossing += [f"{m} -> {t}" for a, b in SEPARATE if m.startswith(a) and t.startswith(b)]
    assert not upward, "imports from a lower layer up:\n" + "\n".join(upward)
    assert not crossing, "imports between separate peers:\n" + "\n".join(crossing)
    assert len(ALLOWED_UPWARD) <= 1
