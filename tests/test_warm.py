"""``python -m paintlight.warm`` compiles what a run uses: afterwards nothing compiles again."""

import pytest

from paintlight import _kernel


@pytest.mark.skipif(_kernel.NUMBA is None, reason="numba is not installed")
def test_warm_compiles_every_entry_point_a_run_uses():
    from paintlight.warm import compile_kernels

    nb = _kernel.NUMBA
    # channels x rigs x (shared, per-pixel lights) x (3 views x 3 paper modes + 3 linear models),
    # and the table decoding of 8- and 16-bit tiles
    assert compile_kernels() == 2 * 2 * 2 * (3 * 3 + 3) + 2
    entry = (nb.fit_fused, nb.fit_linear, nb.residuals, nb.decode_by_table)
    before = [len(f.signatures) for f in entry]
    assert all(n >= 1 for n in before)
    compile_kernels()
    assert [len(f.signatures) for f in entry] == before  # no new specialisation
