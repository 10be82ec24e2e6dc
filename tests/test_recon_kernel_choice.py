"""Which backprojection kernel runs (kernels.selection.selected_kernel), on a CPU with or without AVX-512F.

Runs on every CPU: the CPU's answer is replaced by each case's, so the refusal and the fallback are
checked also where the window kernel exists.
"""

import pytest

from nlos_lab.errors import InvalidParameterError
from nlos_lab.reconstruct.kernels import selection as K
from nlos_lab.reconstruct.kernels import simd


@pytest.fixture
def cpu(monkeypatch):
    monkeypatch.delenv(K.KERNEL_ENV, raising=False)

    def set_avx512(present: bool):
        monkeypatch.setattr(simd, "avx512_available", lambda: present)

    return set_avx512


def test_without_avx512_the_gather_kernel_runs_and_the_window_kernel_is_refused(cpu, monkeypatch):
    cpu(False)
    assert K.selected_kernel() == "gather" and K.kernel_layout() == "time-major"
    monkeypatch.setenv(K.KERNEL_ENV, "window")
    with pytest.raises(InvalidParameterError, match=r"window kernel needs a CPU with AVX-512F.*NLOS_KERNEL=gather"):
        K.selected_kernel()


def test_with_avx512_the_window_kernel_runs_unless_told_otherwise(cpu, monkeypatch):
    cpu(True)
    assert K.selected_kernel() == "window" and K.kernel_layout() == "window"
    monkeypatch.setenv(K.KERNEL_ENV, "gather")
    assert K.selected_kernel() == "gather" and K.kernel_layout() == "time-major"
    assert K.selected_kernel("window") == "window"      # an explicit argument wins over the variable


def test_unknown_names_are_refused_with_the_allowed_ones(cpu, monkeypatch):
    cpu(True)
    with pytest.raises(InvalidParameterError, match=r"kernel 'cuda' \(from the call\); allowed: window, gather"):
        K.selected_kernel("cuda")
    monkeypatch.setenv(K.KERNEL_ENV, "Window")
    with pytest.raises(InvalidParameterError, match=r"kernel 'Window' \(from NLOS_KERNEL\)"):
        K.selected_kernel()
