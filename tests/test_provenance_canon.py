"""The canonical spelling of a span is remembered per span object only while the frames stay the same."""

from maskattn.masking import provenance
from maskattn.masking.provenance import Span


def test_a_remembered_spelling_is_forgotten_when_the_frames_change():
    span = Span(1, 1, 0, 1, 3, 4, axes=("bs", "c"))
    provenance.reset()
    provenance.start(batch=1, frames=2)
    assert provenance._canon(span).axes == ("s", "c")  # one batch row: the frame axis enumerates views only
    assert provenance._canon(span).axes == ("s", "c")  # remembered
    provenance.start(batch=2, frames=2)
    assert provenance._canon(span).axes == ("bs", "c")  # B = 2: the same span object spelled anew
    provenance.reset()


def test_the_remembered_spelling_is_the_computed_one():
    provenance.reset()
    provenance.start(batch=1, frames=2)
    for span in (Span(1, 1, 5, 1, 3, 4, axes=("bs", "c")), Span(1, 1, 13, 2, 3, 4, axes=("b", "c"), view=0)):
        first, again = provenance._canon(span), provenance._canon(span)
        assert first == provenance._spell(span) and again is first
    provenance.reset()
