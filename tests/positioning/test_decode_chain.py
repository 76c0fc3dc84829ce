"""``decode_image``'s chain order: the first firm answer wins; after an ambiguous one (a partial
view only the registry reads) the CNN decoders are not run, FDMA still is."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.positioning.decoding.base import DecodeContext, ImageArray, LampDecode
from app.positioning.decoding.image import first_firm
from app.positioning.decoding.roi import LampRegion
from app.positioning.decoding.verified import VerifiedCnnDecoder


@dataclass
class Stub:
    answer: LampDecode | None
    name: str = "stub"
    cost: float = 0.0
    calls: list[int] = field(default_factory=list)

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        self.calls.append(1)
        return self.answer


AMBIGUOUS = LampDecode("itf", "1234", None, 0.5, "registry", ambiguous=True)
FIRM = LampDecode("fdma", None, 1000.0, 0.9, "fdma")
IMG = np.zeros((8, 8), np.uint8)
REGION: LampRegion = None  # type: ignore[assignment]  (the stubs do not read it)
CTX = DecodeContext(row_time_us=10.0)


def test_cnn_skipped_after_an_ambiguous_answer_fdma_not() -> None:
    proposer = Stub(LampDecode("itf", "9999", None, 0.9, "cnn"))
    cnn = VerifiedCnnDecoder(proposer=proposer, verifier=Stub(None))  # type: ignore[arg-type]
    fdma = Stub(FIRM)
    assert first_firm([Stub(AMBIGUOUS), cnn, fdma], IMG, REGION, CTX) == FIRM
    assert proposer.calls == [] and fdma.calls == [1]
    assert first_firm([Stub(AMBIGUOUS), cnn, Stub(None)], IMG, REGION, CTX) == AMBIGUOUS
    assert proposer.calls == []


def test_first_firm_answer_wins() -> None:
    later = Stub(FIRM)
    first = LampDecode("itf", "1234", None, 0.9, "itf")
    assert first_firm([Stub(None), Stub(first), later], IMG, REGION, CTX) == first
    assert later.calls == []
