"""vpr.vocab: the vocabulary tree against brute force."""

import numpy as np

from vpr.vocab import TreeVocabulary


def test_tree_vocabulary_assigns_like_brute_force_within_a_cluster():
    rng = np.random.default_rng(3)
    x = rng.random((5000, 32)).astype(np.float32)
    voc = TreeVocabulary.train(x, 8, 16)
    w = voc.assign(x[:200])
    assert voc.size == 128 and w.min() >= 0 and w.max() < 128
    top = w // 16
    leaves = voc.leaves[top]  # [200, 16, 32]
    brute = np.argmin(((leaves - x[:200, None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(w % 16, brute)
