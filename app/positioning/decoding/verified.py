"""Blind decoding under heavy blur: the CNN proposes a UID, the matched filter confirms it.

The learned decoder (:mod:`app.positioning.decoding.cnn`) reads any of the 10,000 UIDs in a few
milliseconds, but under heavy blur its own confidence separates right from wrong reads poorly: its
calibrated threshold drops most correct heavy-blur reads to keep the rare confident wrong one out
(wrong reads there are one-digit confusions: 5086 for 5096, 6716 for 6715). The registry-constrained
matched filter (:mod:`app.positioning.decoding.registry`) models the blur physically and has an
open-set check: given one candidate it accepts only if that candidate explains the profile and no
other UID of the 10,000 comes close. So every CNN proposal, whatever its confidence, is put to the
matched filter as a one-lamp registry; what it confirms is returned. On fresh 800 x 800 crops of a
600 px lamp (`bench/decode.py`) this more than doubles blind recall at diagonal K = 50..100 and
perpendicular K = 50 without a wrong UID, for 2..15 ms a lamp (the full 10,000-UID matched filter
costs about 200 ms).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from app.positioning.decoding.base import DecodeContext, ImageArray, LampDecode
from app.positioning.decoding.cnn import MODELS_DIR, CnnDecoder
from app.positioning.decoding.registry import RegistryDecoder
from app.positioning.decoding.roi import LampRegion

#: The heavy-blur fine-tune of the shipped network (``training/README.md``): a better proposer
#: under heavy blur, slightly worse on light blur, so it is tried after the shipped one.
HEAVY_MODEL_PATH = MODELS_DIR / "itf_cnn_heavy.onnx"
#: The shipped network fine-tuned on issue 19's imaging domain (``training/README.md``; offset-
#: and gain-invariant input, ``input_norm`` ``p1p99``): tried first. On the renderer's old
#: defaults it is a crop or two worse than the shipped one in 120, which therefore comes next.
DOMAIN_MODEL_PATH = MODELS_DIR / "itf_cnn_domain.onnx"


def _proposer() -> CnnDecoder:
    return CnnDecoder(min_confidence=0.0)


def _verifier() -> RegistryDecoder:
    """The matched filter as a one-UID registry. A registry decoder lets a partial view
    decide at a smaller outsider margin (``open_ratio_partial``) because its own ratio test
    between candidates guards it; with one candidate that test is empty, so here a partial
    view needs the whole margin. On issue 19's open set (diag100, perp50, JPEG 60 + blur;
    1,000 crops each, the true UID unregistered, so the blind chain's reads are right or
    wrong on their own), 4 of the chain's 8 wrong reads were partial folds passed at the
    smaller margin: at the whole one 4 wrong reads are left (0.13 %, was 0.27 %), and 652
    right ones of 654."""
    return RegistryDecoder(open_ratio_partial=RegistryDecoder.open_ratio)


@dataclass
class VerifiedCnnDecoder:
    """Decoder (see :class:`app.positioning.decoding.base.Decoder`): CNN proposal, matched-filter
    confirmation. ``confidence`` is the verifier's (its log-likelihood-ratio margin)."""

    name: str = "cnn+mf"
    cost: float = 2.5
    proposer: CnnDecoder = field(default_factory=_proposer)
    verifier: RegistryDecoder = field(default_factory=_verifier)
    #: When the proposal is not confirmed, the maximum likelihood's ``candidates`` best UIDs
    #: (:func:`app.positioning.decoding.cnn.ml_candidates`) go to the matched filter as a
    #: registry of that many, which answers one of them only if it also passes the open-set
    #: check against every other UID (0: the proposal alone).
    candidates: int = 0

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        if self.candidates > 0:
            proposal, cands = self.proposer.propose(image, region, context, top=self.candidates)
        else:
            proposal, cands = self.proposer.decode(image, region, context), []
        tried: frozenset[str] = frozenset()
        if proposal is not None and proposal.uid is not None:
            tried = frozenset({proposal.uid})
            check = self.verifier.decode(image, region, replace(context, uids=tried))
            if check is not None and check.uid == proposal.uid and check.confidence > 0.0:
                return replace(proposal, decoder=self.name, confidence=check.confidence)
        pool = frozenset(cands)
        if context.uids is not None:
            pool &= context.uids
        if not pool or pool <= tried:
            return None
        check = self.verifier.decode(image, region, replace(context, uids=pool))
        if check is None or check.uid not in pool or check.confidence <= 0.0 or check.ambiguous:
            return None
        return replace(check, decoder=self.name)


#: The maximum likelihood's candidates of the chain's verified decoders (3 alignments x 3 x 3
#: pair templates), tried as a registry of that many when the proposal is not confirmed. On
#: ``bench.domain``'s goal cells (seed 0, 12 crops each; the domain-trained network then the
#: heavy one) they raised blind success from 92 / 75 / 25 / 50 / 58 / 58 % to 100 / 92 / 58 /
#: 83 / 75 / 67 % (diagonal 15 / 50 / 100 px, perpendicular 50 px, defocus 16 px, JPEG 60 +
#: blur) with no wrong UID; over 320 fresh crops of the blurred cells and 150 negatives (FDMA,
#: steady lamps, noise) no wrong UID either. Cost: ~10 ms more where the proposal alone fails.
CHAIN_CANDIDATES = 27


def verified_decoders() -> list[VerifiedCnnDecoder]:
    """The verified decoders of the blind chain, in order: the domain-trained network's
    proposals (if installed) with :data:`CHAIN_CANDIDATES`, the shipped network's, then the
    heavy-blur network's (if installed). Only the first network hands over candidates: the
    older two's seldom hold the true UID on the domain (5 of 53 failures) and cost 10-20 ms
    each where every decoder fails (``bench.domain``: perpendicular 100 px 144 -> 92 ms,
    3 rows per tau at 50 px 424 -> 226 ms a crop, the same reads)."""
    out: list[VerifiedCnnDecoder] = []
    if CnnDecoder.available(Path(DOMAIN_MODEL_PATH)):
        domain = CnnDecoder(model_path=DOMAIN_MODEL_PATH, min_confidence=0.0)
        out.append(
            VerifiedCnnDecoder(
                name="cnn-domain+mf", cost=2.4, proposer=domain, candidates=CHAIN_CANDIDATES
            )
        )
    out.append(VerifiedCnnDecoder(candidates=0 if out else CHAIN_CANDIDATES))
    if CnnDecoder.available(Path(HEAVY_MODEL_PATH)):
        heavy = CnnDecoder(model_path=HEAVY_MODEL_PATH, min_confidence=0.0)
        out.append(VerifiedCnnDecoder(name="cnn-heavy+mf", cost=2.6, proposer=heavy))
    return out
