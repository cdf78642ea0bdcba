"""Pure DSP for the localizer: spectra, sub-bin frequency estimation, anchor sideband search, SNR, phase, Doppler.

Conventions (hw_docs/frames.md §6): a frame is a complex cube ``(rx, chirps, samples)``; batches add a leading
axis ``B``. Frequencies are expressed in FFT **bins** ``kappa = f / (fs / N)`` (float, may be fractional or negative;
everything wraps modulo ``N``). Complex amplitudes and DTFT values use the **centred** time index
``n_c = n − (N − 1)/2``, which decouples phase from frequency errors. A unit-amplitude tone at ``kappa`` is
``exp(+j 2π kappa n_c / N)``; its DTFT at ``kappa`` is ``N``.

"Blocks" ``Q = rx · chirps`` are the independent rows of one frame, ordered ``q = rx_index · chirps + chirp``.
Nothing here knows about radars, anchors or calibration; see :mod:`mifly.core.localizer` for that.

The submodules, each importing only the ones listed before it:

* :mod:`~mifly.core.dsp.kernels` — single-threaded BLAS, glibc heap headroom, the batched product ``bmm``;
* :mod:`~mifly.core.dsp.spectra` — cube preparation, Hann and padded power spectra, noise floor and noise per bin,
  Gaussian peak offset, Gamma(Q) quantile factors;
* :mod:`~mifly.core.dsp.tones` — steering and DTFT, tone columns, the joint multi-tone fit, Newton refinement,
  the polynomial trend basis, the frequency CRB;
* :mod:`~mifly.core.dsp.baseline` — the paper's plain FFT peak pick and its Eq. 7 SNR;
* :mod:`~mifly.core.dsp.sideband` — the estimator ``find_sideband_pair`` (detection, CLEAN rounds, RELAX fits),
  phase difference and Doppler from the sidebands' amplitudes. It alone uses :mod:`mifly.core.detection`
  (the scan statistic), which in turn uses only :mod:`~mifly.core.dsp.spectra`.

This package presents the public names of all of them (``dsp.find_sideband_pair``); the private helpers are
imported from their submodule.
"""
from mifly.core.dsp.kernels import HEAP_HEADROOM_BYTES, bmm, heap_headroom, single_thread_blas
from mifly.core.dsp.spectra import (block_power_sum, centred_index, gamma_median_factor, gaussian_peak_offset,
                                    hann_power_spectrum, noise_floor, noise_per_bin, prepare_cube)
from mifly.core.dsp.tones import dtft, frequency_crb_bins2, newton_refine, polynomial_basis
from mifly.core.dsp.baseline import BaselinePeak, baseline_peak, paper_snr_db
from mifly.core.dsp.sideband import (SEARCH_DEFAULTS, SidebandPair, doppler_hz_from_sidebands, find_sideband_pair,
                                     phase_difference)

__all__ = [
    "bmm", "prepare_cube", "centred_index", "polynomial_basis", "single_thread_blas", "heap_headroom", "dtft", "newton_refine", "hann_power_spectrum", "gaussian_peak_offset",
    "gamma_median_factor", "noise_floor", "noise_per_bin", "paper_snr_db", "phase_difference", "doppler_hz_from_sidebands",
    "frequency_crb_bins2", "SidebandPair", "find_sideband_pair", "BaselinePeak", "baseline_peak",
    "block_power_sum", "HEAP_HEADROOM_BYTES", "SEARCH_DEFAULTS",
]
