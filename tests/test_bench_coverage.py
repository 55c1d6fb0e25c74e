"""``metrics.coverage_block``: the validation block chosen by input coverage (the rule of the benchmark's
``--only coverage`` row, docs/benchmarks.md), checked against hand counts."""

import numpy as np
import pytest

from hnfn_auv.ident.metrics import INPUT_RANGE_MARGIN, coverage_block, first_input_excursion


def test_ramp_counts_by_hand_and_tie_goes_to_the_latest_block():
    # blocks of 2: {0,1} lies below the rest's [2, 9] (widened by 1 % of 7), {8,9} above [0, 7]; the
    # three middle blocks lie inside: counts 2, 0, 0, 0, 2 and the tie among the zeros goes to the latest
    cb = coverage_block(np.arange(10.0))
    assert cb.edges == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10)]
    assert cb.excursions == [2, 0, 0, 0, 2]
    assert cb.block == 3


def test_two_inputs_margin_missing_samples_and_the_last_block_takes_the_rest():
    a = [0, 0, 1, 1, 0, 1, 0.5, 0.5, 0, 1, 1.005]
    b = [0, 0, 0, 0, 2, 0, 0, 0, 0, np.nan, 0]
    U = np.column_stack([a, b])
    cb = coverage_block(U)
    assert cb.edges == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 11)]  # 11 // 5 = 2, the last block 3 samples
    # block 3 (rows 4, 5): b = 2 where the other blocks' b spans [0, 0]: one sample. Block 5: a = 1.005 is
    # within 1 % of the others' span [0, 1]; the missing b is no excursion
    assert cb.excursions == [0, 0, 1, 0, 0]
    assert cb.block == 4
    # without the margin 1.005 counts, and the latest block with no excursion is block 4
    cb0 = coverage_block(U, margin=0.0)
    assert cb0.excursions == [0, 0, 1, 0, 1]
    assert cb0.block == 3


def test_counts_agree_with_the_first_excursion_test():
    rng = np.random.default_rng(3)
    U = np.cumsum(rng.standard_normal((203, 3)), axis=0)  # drifting inputs: most blocks leave the others' range
    cb = coverage_block(U, n_blocks=4)
    for (s, e), c in zip(cb.edges, cb.excursions):
        blk, rest = U[s:e], np.vstack([U[:s], U[e:]])
        assert (c == 0) == (first_input_excursion(blk, rest, INPUT_RANGE_MARGIN) == len(blk))
        assert 0 <= c <= e - s
    assert cb.excursions[cb.block] == min(cb.excursions)


@pytest.mark.parametrize("U, n", [(np.zeros((4, 1)), 5), (np.zeros((10, 1)), 1), (np.zeros((10, 1)), 2.5),
                                  (np.zeros((2, 2, 2)), 5)])
def test_bad_arguments_are_one_line_errors(U, n):
    with pytest.raises(ValueError, match="coverage_block"):
        coverage_block(U, n_blocks=n)
