"""The CMU-35 missing-data benchmark's protocol check: the representation and the errors reproduce
the two published nearest-neighbour rows (GPmat's fgplvm README, to the printed digits)."""

from __future__ import annotations

import numpy as np
import pytest

from torch_gpdm.datasets.cmu35 import HIDDEN, angle_errors, load_cmu35, nearest_neighbour

from conftest import require_file


@pytest.fixture(scope="module")
def benchmark():
    return load_cmu35(require_file("cmu_mocap_walk/cmu35WalkJog.mat").parent)


def test_the_representation_has_the_published_shape(benchmark):
    assert sum(len(s) for s in benchmark.train) == 2613 and len(benchmark.train) == 31
    assert benchmark.test.shape == (124, 59)
    assert np.isfinite(benchmark.stacked).all() and (benchmark.sd > 0).all()


# GPmat's fgplvm README, as the benchmark definition quotes it (not NEAREST_NEIGHBOUR_DIGITS: the test
# must not read the expected values from the code under test)
@pytest.mark.parametrize("space, part, published", [
    ("standardised", "leg", (13.498, 4.444)), ("standardised", "body", (20.856, 2.622)),
    ("angle", "leg", (14.010, 4.112)), ("angle", "body", (30.888, 3.198)),
])
def test_nearest_neighbour_rows_match_the_published_table(benchmark, space, part, published):
    predicted = nearest_neighbour(benchmark, part, space)
    errors = angle_errors(benchmark.test[62:, HIDDEN[part]], predicted, HIDDEN[part], benchmark.scale)
    assert round(errors["SC"], 3) == published[0] and round(errors["RA"], 3) == published[1]
