"""Constants shared by the numpy and numba kernels."""

#: largest specular coefficient Cs (16 x the clip level): beyond it a lobe is not plausible
KS_MAX = 16.0
#: trust region of one LM step: at most this much in a slope, and in log n
MAX_SLOPE_STEP = 0.15
MAX_LOGN_STEP = 0.7
#: LM stops (naive stage) before trying a step whose predicted change is below PRED_TOL x the
#: search's tolerance, relative (``_kernel.Search.lm_tol``)
PRED_TOL = 0.5
#: shininess regions of the coarse search (broad lobes: n <= N_SPLIT); the best node of the
#: other region is a second LM start where its cost is below ``Search.second_start`` x the
#: first result (the "thorough" search; the default "fast" one has none)
N_SPLIT = 9.0
#: the second start is a race: it takes this many LM steps and continues to convergence only
#: where it is then already below the first start's converged cost. Run to convergence
#: everywhere, it cost 5 of a dome pixel's 11.5 LM iterations (a tile of the end-to-end
#: benchmark's capture) and most of them lost; the race keeps its answers at 7.2 iterations
#: (held-out PSNR within 0.02 dB of it on synthetic dome captures, where dropping the second
#: start from that search lost up to 1.3 dB; ``make evaluate``'s held-out RMS within 0.2 %).
#: The fast search has no second start: on its 9-node grid adding one changed no held-out score
#: by more than 0.04 dB (``bench.search``'s captures and five synthetic domes)
SECOND_TRIAL = 1
