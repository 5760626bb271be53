"""The caption metrics are the COCO-caption pipeline's: pycocoevalcap's PTBTokenizer and scorers, run as
``COCOEvalCap`` runs them, on texts whose tokenisation is not trivial."""

import pytest

from motvla.train.callbacks.reasoning_metrics import CaptionScorer

pytest.importorskip("pycocoevalcap")

TARGETS = {
    "robot": [
        "Move toward the red cube.",
        "Pick up the red cube; don't drop it!",
        "Move it to the green cube's top-left corner.",
        "Stack the red cube on top of the green cube.",
    ],
    "shapes": ["A blue, 3-sided triangle.", "It isn't a circle -- it's a square.", "Two (2) shapes."],
}
PREDICTIONS = {
    "robot": [
        "Move toward the red cube",
        "Pick up the red cube, don't drop it.",
        "Move it to the green cube's top left corner.",
        "",
    ],
    "shapes": ["A blue 3-sided triangle!", "It is n't a circle; it's a square.", "Two shapes"],
}


def _reference(targets, predictions):
    """pycocoevalcap as COCOEvalCap.evaluate runs it: tokenize gts and res, then each scorer."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.meteor.meteor import Meteor
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    tok = PTBTokenizer()
    gts = tok.tokenize({i: [{"caption": t}] for i, t in enumerate(targets)})
    res = tok.tokenize({i: [{"caption": p}] for i, p in enumerate(predictions)})
    meteor = Meteor()
    try:
        return {
            "bleu4": Bleu(4).compute_score(gts, res, verbose=0)[0][3],
            "cider": Cider().compute_score(gts, res)[0],
            "meteor": meteor.compute_score(gts, res)[0],
        }
    finally:
        meteor.close() if hasattr(meteor, "close") else None


def test_scores_equal_pycocoevalcaps_pipeline_in_one_tokenizer_run(monkeypatch):
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    calls = []
    real = PTBTokenizer.tokenize
    monkeypatch.setattr(PTBTokenizer, "tokenize", lambda self, c: calls.append(len(c)) or real(self, c))
    scorer = CaptionScorer(meteor=True)
    try:
        got = scorer.score_sources(
            {
                src: (
                    {str(i): t for i, t in enumerate(TARGETS[src])},
                    {str(i): p for i, p in enumerate(PREDICTIONS[src])},
                )
                for src in TARGETS
            }
        )
    finally:
        scorer.close()
    assert len(calls) == 1 and calls[0] == 2 * sum(len(v) for v in TARGETS.values())  # one JVM run for all
    monkeypatch.setattr(PTBTokenizer, "tokenize", real)
    for src in TARGETS:
        want = _reference(TARGETS[src], PREDICTIONS[src])
        assert got[src] == pytest.approx(want, abs=1e-9), src
        assert 0 < want["bleu4"] < 1  # neither trivial nor perfect: the tokenisation decides the value
