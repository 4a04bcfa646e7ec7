"""orbax checkpoints of a training run: items `state` (TrainState), `data` (grain iterator state), `config` (JSON).

Saves are asynchronous (orbax writes to a temporary folder and renames it when complete, so a killed save leaves the
previous checkpoint usable) and the manager keeps the newest `keep`. Restores take the target shardings from an
abstract state (`jax.ShapeDtypeStruct`s carrying `NamedSharding`s), so a run saved on one mesh restores onto any
other. Before reading any array the saved parameter shapes are compared with the config's, and a mismatch is an error
that names the parameters.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp

from sp_jax.errors import UserError
from sp_jax.train.optim import path_str
from sp_jax.train.state import TrainState


def _saved_shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: hasattr(x, "shape"))[0]
    return {path_str(p): tuple(x.shape) for p, x in leaves if hasattr(x, "shape")}


def check_param_shapes(saved: Any, expected: Any, where: str) -> None:
    """Raise ValueError naming every parameter missing, unexpected or of another shape in `saved` vs `expected`."""
    have, want = _saved_shapes(saved), _saved_shapes(expected)
    problems = [f"missing {k} {want[k]}" for k in sorted(want.keys() - have.keys())]
    problems += [f"unexpected {k} {have[k]}" for k in sorted(have.keys() - want.keys())]
    problems += [
        f"{k}: saved {have[k]}, config {want[k]}" for k in sorted(want.keys() & have.keys()) if have[k] != want[k]
    ]
    if problems:
        shown = "; ".join(problems[:20]) + (f"; ... ({len(problems)} in all)" if len(problems) > 20 else "")
        raise UserError(f"{where}: checkpoint parameters do not match the config: {shown}")


@contextlib.contextmanager
def _readable(where: str) -> Iterator[None]:
    """A damaged checkpoint (truncated or corrupted files) is a UserError naming it, not orbax's raw error."""
    try:
        yield
    except Exception as e:  # orbax / tensorstore / asyncio raise many unrelated types for a damaged checkpoint
        first = (str(e).strip().splitlines() or [""])[0][:300]
        raise UserError(
            f"{where}: unreadable checkpoint ({type(e).__name__}: {first}); remove that step's folder to resume from "
            "an earlier one"
        ) from e


class Checkpointer:
    """Checkpoints under `directory` (usually WORKDIR/checkpoints)."""

    def __init__(self, directory: str | Path, *, keep: int = 3, async_save: bool = True):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=async_save, create=True)
        handlers = {
            "state": ocp.StandardCheckpointHandler(),
            "data": grain.checkpoint.CheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        }
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state: TrainState, data_iter: Any, config: dict[str, Any]) -> None:
        """Start saving (returns before the write finishes when async); an existing `step` is left as it is."""
        if step in self._manager.all_steps():
            return
        args = {
            "state": ocp.args.StandardSave(state),
            "data": grain.checkpoint.CheckpointSave(data_iter),
            "config": ocp.args.JsonSave(config),
        }
        self._manager.save(step, args=ocp.args.Composite(**args), force=True)

    def saved_config(self, step: int) -> dict[str, Any]:
        with _readable(f"{self.directory}/{step}"):
            return self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config

    def restore(self, abstract_state: TrainState, data_iter: Any, step: int | None = None) -> TrainState:
        """Restore `state` onto `abstract_state`'s shardings and set `data_iter` to where the run was."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{self.directory}: no checkpoint to restore")
        with _readable(f"{self.directory}/{step}"):
            saved = self._manager.item_metadata(step)["state"].tree["params"]
        check_param_shapes(saved, abstract_state.params, f"{self.directory}/{step}")
        args = {
            "state": ocp.args.StandardRestore(abstract_state),
            "data": grain.checkpoint.CheckpointRestore(data_iter),
        }
        with _readable(f"{self.directory}/{step}"):
            return self._manager.restore(step, args=ocp.args.Composite(**args)).state

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()


def restore_params(directory: str | Path, abstract_params: Any, step: int | None = None) -> Any:
    """Only the parameters of the checkpoint in `directory` (a Checkpointer folder), onto their target shardings.

    Stage 2 starts here from stage 1: its optimiser state (of another group structure) is not read at all.
    """
    directory = Path(directory).absolute()
    options = ocp.CheckpointManagerOptions(create=False, read_only=True)
    manager = ocp.CheckpointManager(directory, options=options, item_handlers={"state": ocp.PyTreeCheckpointHandler()})
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{directory}: no checkpoint to take parameters from")
    with _readable(f"{directory}/{step}"):
        saved = manager.item_metadata(step)["state"].tree["params"]
    check_param_shapes(saved, abstract_params, f"{directory}/{step}")
    item = {"params": abstract_params}
    restore = ocp.args.PyTreeRestore(
        item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item), partial_restore=True
    )
    with _readable(f"{directory}/{step}"):
        params = manager.restore(step, args=ocp.args.Composite(state=restore))["state"]["params"]
    manager.close()
    return params
