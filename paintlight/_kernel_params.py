"""Constants shared by the numpy and numba kernels."""

#: largest specular coefficient Cs (16 x the clip level): beyond it a lobe is not plausible
KS_MAX = 16.0
