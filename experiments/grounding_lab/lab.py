"""The grounding lab: tests/test_grounding.py's training and scoring on variants of its coloured-squares task, about a
minute of CPU per run, to find what a from-scratch SpatialPoint can learn to read quickly and what it cannot.

    python experiments/grounding_lab/lab.py --seeds 1 2 3                        # the test's task: one red square
    python experiments/grounding_lab/lab.py --model demo --colours 3 --named     # three squares, the question names one
    python experiments/grounding_lab/lab.py --model demo --colours 3             # three squares, always the red one

Prints one JSON line per seed: the held-out image-dependence gap (answer CE with another frame's image minus with its
own, nats/token), the fraction of greedy answers inside the target square, the last training loss. README.md beside
this file has the measured table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
import test_grounding as task_lib  # noqa: E402  (the test is the one source of the task and its training loop)

from sp_jax.configs import common  # noqa: E402
from sp_jax.configs import demo as demo_config  # noqa: E402
from sp_jax.configs import mini as mini_config  # noqa: E402
from sp_jax.input_pipeline import processor as processor_lib  # noqa: E402

COLOURS = {"red": (220, 30, 30), "green": (30, 200, 30), "blue": (30, 30, 220)}


def scenes(colours: int, named: bool, single: float) -> task_lib.Scenes:
    """Frames with `colours` non-overlapping squares (red, green, blue). The target is red unless `named` (then a
    random one, named in the question); a fraction `single` of the training frames shows the target alone (the
    held-out frames always show all `colours`)."""

    def make(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
        rng = np.random.default_rng(seed)
        images = np.full((n, task_lib.SIZE, task_lib.SIZE, 3), 128, np.uint8)
        boxes, questions = [], []
        for i in range(n):
            target = int(rng.integers(colours)) if named else 0
            alone = rng.random() < single and i < task_lib.TRAIN  # the draw always made: the frames of single=0 stay
            placed: dict[int, tuple[int, int, int]] = {}
            for k in [target] if alone else range(colours):
                for _ in range(100):  # rejection sampling of a free spot
                    s = int(rng.integers(*task_lib.SQUARE))
                    x0, y0 = (int(c) for c in rng.integers(0, task_lib.SIZE - s, 2))
                    if all(x0 + s <= a or a + t <= x0 or y0 + s <= b or b + t <= y0 for a, b, t in placed.values()):
                        break
                placed[k] = (x0, y0, s)
                images[i, y0 : y0 + s, x0 : x0 + s] = list(COLOURS.values())[k]
            boxes.append(placed[target])
            questions.append(f"Point to the {list(COLOURS)[target]} square.")
        return images, np.asarray(boxes), questions

    return make


def question_first_prompt(self: processor_lib.Processor, instruction: str) -> str:
    """`Processor.prompt_text` with the instruction before the image (and depth): under causal attention the image
    tokens can then attend to the question. The experiment's variant; sp-jax keeps Qwen's image-then-text order."""
    messages = [{"role": "user", "content": [{"type": "text", "text": instruction}, *self.media_content()]}]
    return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)


def demo_of_width(width: int, tied: bool = True):
    """The demo's model shape (4 text layers, DeepStack 0 and 1) at another `tiny_model` width, its embedding tied
    to the LM head or not."""

    def get_config(arg: str | None = None):
        c = demo_config.get_config(arg)
        c.model.update(common.tiny_model(width=width, vision_layers=2, text_layers=4, deepstack=(0, 1)))
        c.model.tie_word_embeddings = tied
        return c

    return get_config


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--model", choices=["mini", "demo"], default="mini", help="the test's mini model or the demo's size")
    p.add_argument("--colours", type=int, default=1, choices=[1, 2, 3])
    p.add_argument("--named", action="store_true", help="the target's colour varies and the question names it")
    p.add_argument("--single", type=float, default=0.0, help="fraction of training frames that show the target alone")
    p.add_argument("--square", type=int, nargs=2, default=list(task_lib.SQUARE), help="side range, pixels")
    p.add_argument("--steps", type=int, default=task_lib.STEPS)
    p.add_argument("--lr", type=float, default=task_lib.LR)
    p.add_argument("--batch", type=int, default=task_lib.BATCH)
    p.add_argument("--width", type=int, default=64, help="--model demo: its tiny_model width (the demo's: 64)")
    p.add_argument("--train", type=int, default=task_lib.TRAIN, help="training frames (the held-out 64 are extra)")
    p.add_argument("--question-first", action="store_true", help="the instruction before the image in the prompt")
    p.add_argument("--b2", type=float, default=0.999, help="AdamW's second-moment decay")
    p.add_argument("--untied", action="store_true", help="--model demo: an LM head of its own, not the embedding")
    args = p.parse_args()
    if args.question_first:
        processor_lib.Processor.prompt_text = question_first_prompt
    task_lib.SQUARE, task_lib.TRAIN = tuple(args.square), args.train
    get_config = demo_of_width(args.width, not args.untied) if args.model == "demo" else mini_config.get_config
    for seed in args.seeds:
        start = time.time()
        task = task_lib.make_task(seed, scenes(args.colours, args.named, args.single), get_config)
        result = task_lib.train_and_score(seed, steps=args.steps, task=task, lr=args.lr, batch=args.batch, b2=args.b2)
        print(
            json.dumps({"seed": seed, **{k: round(v, 4) for k, v in result.items()}, "s": round(time.time() - start)})
        )


if __name__ == "__main__":
    main()
