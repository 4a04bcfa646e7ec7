"""`train.metrics.train_flops_per_step` against FLOPs counted by hand: packed samples attend only within themselves."""

import numpy as np

from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig
from sp_jax.train import metrics

# 2 layers, 2 query heads / 1 kv head of 4, hidden 8, MLP 16, vocabulary 10.
CFG = ModelConfig().replace(
    text=dict(
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=4,
        hidden_size=8,
        intermediate_size=16,
        vocab_size=10,
        mrope_section=(1, 1, 0),
    )
)


def test_packed_segments_count_their_own_causal_attention():
    mask = np.array([[1, 1, 1, 2, 2, 0], [1, 1, 1, 1, 1, 1]], np.int32)  # row 0: samples of 3 and 2 tokens + padding
    batch = Batch(input_ids=np.zeros_like(mask), attention_mask=mask, positions=np.zeros((3, *mask.shape), np.int32))
    assert metrics.segment_lengths(batch) == [3, 2, 6]
    # Per token and layer: q 8*2*4 + k, v 2*8*1*4 + o 2*4*8 + MLP 3*8*16 = 64 + 64 + 64 + 384 = 576 multiply-adds;
    # 12 token slots x 2 layers x 2 FLOPs = 27648.
    layers = 12 * 2 * 2 * 576
    # Causal attention per sample of L tokens: scores + weighted values, 2 x 2 FLOPs per query-key pair, head and
    # layer, L^2 / 2 pairs: 4 * 2 layers * 2 heads * 4 dims * L^2 / 2 = 32 L^2.
    attention = 32 * (3**2 + 2**2 + 6**2)
    head = 3 * 2 * 10 * 8  # 3 supervised tokens through the 10 x 8 head
    want = 3 * (layers + attention + head)  # forward + backward
    assert want == 89088
    got = metrics.train_flops_per_step(CFG, 2, 6, 3, [], metrics.segment_lengths(batch))
    assert got == want
    # Without segment lengths every row is one sample of the whole row: 2 x 32 x 6^2.
    assert metrics.train_flops_per_step(CFG, 2, 6, 3, []) == 3 * (layers + 2 * 32 * 36 + head)
