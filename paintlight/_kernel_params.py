"""Constants shared by the numpy and numba kernels."""

#: largest specular coefficient Cs (16 x the clip level): beyond it a lobe is not plausible
KS_MAX = 16.0
#: trust region of one LM step: at most this much in a slope, and in log n
MAX_SLOPE_STEP = 0.15
MAX_LOGN_STEP = 0.7
#: LM stops when an accepted step changes the cost by less than this fraction. A tighter
#: tolerance buys iterations in flat valleys (a weak broad lobe traded against the diffuse
#: term) that move the predicted values by a small fraction of the fit's own RMS
LM_TOL = 1e-4
#: ... or (naive stage), before trying it, when the step's predicted change is below
#: PRED_TOL * LM_TOL relative
PRED_TOL = 0.5
#: shininess regions of the coarse search (broad lobes: n <= N_SPLIT); the best node of the
#: other region is a second LM start where its cost is below SECOND_START x the first result
N_SPLIT = 9.0
SECOND_START = 2.0
#: the second start is a race: it takes this many LM steps and continues to convergence only
#: where it is then already below the first start's converged cost. Run to convergence
#: everywhere, it cost 5 of a dome pixel's 11.5 LM iterations (a tile of the end-to-end
#: benchmark's capture) and most of them lost; the race keeps its answers at 7.2 iterations
#: (held-out PSNR within 0.02 dB of it on synthetic dome captures, where dropping the second
#: start lost up to 1.3 dB; ``make evaluate``'s held-out RMS within 0.2 %)
SECOND_TRIAL = 1
