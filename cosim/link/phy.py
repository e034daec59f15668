"""The 802.11p OFDM physical layer of a 10 MHz channel: each data rate's modulation and
code, a frame's airtime in whole OFDM symbols, and its error rate from the SINR.

Airtime (IEEE 802.11-2020 clause 17, at half clock): the PLCP preamble (32 us) and the
SIGNAL symbol (8 us), then ``ceil((16 service + 8 x MPDU bytes + 6 tail) / N_DBPS)``
data symbols of 8 us each, where N_DBPS is the data bits one symbol carries at the rate.

Errors: the NIST error-rate model (J. Miller, "Validation of 802.11a/UWB integration",
NIST, 2003; the model ns-3 and Veins use), built here from its formulas:

* the uncoded bit error rate of the modulation at SINR s (linear, over the channel's
  bandwidth): BPSK Q(sqrt(2s)), QPSK Q(sqrt(s)), and the Gray-coded square-QAM
  approximations 3/4 Q(sqrt(s/5)) (16-QAM), 7/12 Q(sqrt(s/21)) (64-QAM);
* the hard-decision Viterbi decoder's union bound on the bit error rate,
  ``Pb <= 1/(2k) x sum_d beta_d D^d`` with ``D = sqrt(4p(1-p))`` the Bhattacharyya
  parameter of the coded bits, over the distance spectrum (beta_d, from the free
  distance up) of the K = 7 (133, 171) code at rate 1/2 and of its punctured rates
  2/3 and 3/4 (k = 1, 2, 3 input bits per trellis step; Proakis, *Digital
  Communications*; Haccoun and Begin, IEEE Trans. Commun. 1989);
* frame success ``(1 - Pb)^n`` over the n coded bits: the 24-bit SIGNAL field at BPSK
  1/2 and the data field (service, MPDU and tail bits) at the rate's MCS.

So PER rises with frame length and with the MCS's order, and falls to 0 as the SINR
grows: the model has no error floor. It is a hard-decision bound, and so 3-4 dB
pessimistic against soft-decision link-level curves (WiLabV2Xsim's QPSK 1/2 reaches
10 % PER at 2.9-3.4 dB where this model needs 6.4-7.0 dB); ``benchmarks/bench_phy.py``
prints both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.special import erfc

Modulation = Literal["BPSK", "QPSK", "16-QAM", "64-QAM"]

PREAMBLE_S = 32e-6              # short + long training fields, 10 MHz
SIGNAL_S = 8e-6                 # the SIGNAL symbol: rate and length, always BPSK 1/2
SYMBOL_S = 8e-6                 # one OFDM symbol with its guard interval, 10 MHz
SIGNAL_BITS = 24
SERVICE_BITS = 16
TAIL_BITS = 6


@dataclass(frozen=True)
class Mcs:
    """One 802.11p data rate: its modulation, code rate k/n and data bits per symbol."""

    rate_bps: float
    modulation: Modulation
    code_k: int                     # the punctured code takes k bits per trellis step
    code_n: int
    data_bits_per_symbol: int       # N_DBPS

    @property
    def name(self) -> str:
        return f"{self.modulation} {self.code_k}/{self.code_n}"


MCS_TABLE = (
    Mcs(3e6, "BPSK", 1, 2, 24), Mcs(4.5e6, "BPSK", 3, 4, 36),
    Mcs(6e6, "QPSK", 1, 2, 48), Mcs(9e6, "QPSK", 3, 4, 72),
    Mcs(12e6, "16-QAM", 1, 2, 96), Mcs(18e6, "16-QAM", 3, 4, 144),
    Mcs(24e6, "64-QAM", 2, 3, 192), Mcs(27e6, "64-QAM", 3, 4, 216),
)
SIGNAL_MCS = MCS_TABLE[0]

# Distance spectra of the 802.11 convolutional code, (free distance, beta_d for d =
# d_free, d_free + 1, ...), by k of the code rate k/(k+1).
DISTANCE_SPECTRA = {
    1: (10, (36, 0, 211, 0, 1404, 0, 11633, 0, 77433, 0, 502690, 0, 3322763, 0, 21292910, 0,
             134365911)),
    2: (6, (3, 70, 285, 1276, 6160, 27128, 117019, 498860, 2103891, 8784123)),
    3: (5, (42, 201, 1492, 10469, 62935, 379644, 2253373, 13073811, 75152755, 428005675)),
}


def mcs_for(rate_bps: float) -> Mcs:
    """The MCS of an 802.11p rate; ValueError for any other rate."""
    for mcs in MCS_TABLE:
        if math.isclose(mcs.rate_bps, rate_bps):
            return mcs
    raise ValueError(f"{rate_bps / 1e6:g} Mbps is not an 802.11p rate of a 10 MHz channel")


def data_symbols(mpdu_bits: np.ndarray | float, rate_bps: float) -> np.ndarray:
    """Whole OFDM symbols of a frame's data field: service + MPDU + tail bits, padded."""
    bits = SERVICE_BITS + np.asarray(mpdu_bits, dtype=np.float64) + TAIL_BITS
    return np.ceil(bits / mcs_for(rate_bps).data_bits_per_symbol)


def airtime_s(mpdu_bits: np.ndarray | float, rate_bps: float,
              plcp_s: float = PREAMBLE_S + SIGNAL_S) -> np.ndarray:
    """How long one frame holds the medium: PLCP preamble and SIGNAL, then its symbols."""
    return plcp_s + SYMBOL_S * data_symbols(mpdu_bits, rate_bps)


def uncoded_ber(modulation: Modulation, sinr: np.ndarray) -> np.ndarray:
    """Bit error rate of the modulation alone at linear SINR ``sinr`` (AWGN, Gray coding)."""
    scale, share = {"BPSK": (1.0, 1.0), "QPSK": (2.0, 1.0), "16-QAM": (10.0, 0.75),
                    "64-QAM": (42.0, 7.0 / 12.0)}[modulation]
    return share * 0.5 * erfc(np.sqrt(np.maximum(sinr, 0.0) / scale))


def coded_ber(channel_ber: np.ndarray, code_k: int) -> np.ndarray:
    """The Viterbi decoder's union bound on the decoded bit error rate, at most 1."""
    d_free, beta = DISTANCE_SPECTRA[code_k]
    p = np.asarray(channel_ber, dtype=np.float64)
    bhattacharyya = np.sqrt(4.0 * p * (1.0 - p))
    bound = sum(b * bhattacharyya ** (d_free + i) for i, b in enumerate(beta) if b)
    return np.minimum(bound / (2.0 * code_k), 1.0)


def success(sinr: np.ndarray, bits: np.ndarray | float, mcs: Mcs) -> np.ndarray:
    """Probability that ``bits`` coded at ``mcs`` all decode: (1 - Pb)^bits, in log space."""
    pb = coded_ber(uncoded_ber(mcs.modulation, sinr), mcs.code_k)
    with np.errstate(divide="ignore"):
        return np.exp(np.asarray(bits, dtype=np.float64) * np.log1p(-pb))


def packet_error_rate(sinr_db: np.ndarray | float, mpdu_bits: np.ndarray | float,
                      rate_bps: float) -> np.ndarray:
    """PER of a frame of ``mpdu_bits`` at ``rate_bps``: its SIGNAL field or its data fails."""
    sinr = 10.0 ** (np.asarray(sinr_db, dtype=np.float64) / 10.0)
    data_bits = SERVICE_BITS + np.asarray(mpdu_bits, dtype=np.float64) + TAIL_BITS
    ok = success(sinr, SIGNAL_BITS, SIGNAL_MCS) * success(sinr, data_bits, mcs_for(rate_bps))
    return 1.0 - ok


def sinr_for_per(per: float, mpdu_bits: float, rate_bps: float,
                 lo_db: float = -10.0, hi_db: float = 50.0) -> float:
    """The SINR (dB) at which a frame's PER is ``per``, by bisection (PER falls with SINR)."""
    for _ in range(80):
        mid = 0.5 * (lo_db + hi_db)
        if packet_error_rate(mid, mpdu_bits, rate_bps) > per:
            lo_db = mid
        else:
            hi_db = mid
    return 0.5 * (lo_db + hi_db)
