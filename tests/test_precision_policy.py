"""The matmul precision policy (docs/testing.md): production sets none. Importing every command leaves
`jax_default_matmul_precision` unset, and no matrix product of the train step (towers, decoder, chunked loss, forward
and backward) carries a precision of its own, so on GPU/TPU they run at the backend's default as documented.

On XLA:CPU every precision gives the same bits, so no numerical test here could see a policy change; this one reads
the setting and the traced program instead.
"""

import jax
from helpers import mini_batch
from jax.extend.core import ClosedJaxpr, Jaxpr

import sp_jax.cli  # noqa: F401  (every command's modules, as `sp-jax` imports them)
from sp_jax.configs import common, mini
from sp_jax.models.adapter import build_model
from sp_jax.train import step as st


def _dot_precisions(jaxpr: Jaxpr) -> list:
    """The `precision` of every dot_general in `jaxpr` and the programs nested in it (scan, remat, custom rules)."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            found.append(eqn.params["precision"])
        for value in eqn.params.values():
            for sub in value if isinstance(value, tuple | list) else (value,):
                if isinstance(sub, ClosedJaxpr):
                    found += _dot_precisions(sub.jaxpr)
                elif isinstance(sub, Jaxpr):
                    found += _dot_precisions(sub)
    return found


def test_production_sets_no_matmul_precision():
    assert jax.config.jax_default_matmul_precision is None
    c = mini.get_config()
    model = build_model(common.model_config_from(c))
    params = jax.eval_shape(model.init, jax.random.key(0))
    trainable = jax.tree.map(lambda _: True, params)
    grads = st.accumulated_grads(model, trainable, chunk=c.train.logits_chunk)
    precisions = _dot_precisions(jax.make_jaxpr(grads)(params, mini_batch()).jaxpr)
    assert len(precisions) > 20  # the towers', the decoder's and the loss's products, forward and backward
    assert set(precisions) == {None}, set(precisions)
