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


def test_teacher_forced_slow_records_get_token_accuracy_but_no_text_metric():
    """A teacher-forced slow record's decoded "prediction" of a model that copies its input is the target shifted
    by one, which reads as the target once stripped: BLEU-4 1.0 at token accuracy 0.0 (what stage 1's output showed
    for slow/shapes). Such records get token accuracy and exact match only; a fast source beside them keeps its
    text metrics."""
    from types import SimpleNamespace

    from motvla.train.callbacks.reasoning_metrics import ReasoningMetrics

    def record(source, **extra):
        text = "there is a red cube left of the green cube"  # long enough for 4-grams: BLEU-4 1.0 when equal
        return {"source": source, "key": "k", "prompt": "What is it?", "target": text, "prediction": text,
                "correct": 0, "total": 9, "image": None, **extra}  # fmt: skip

    logged = {}
    module = SimpleNamespace(
        val_records=[record("slow/shapes", teacher_forced=True, exact=False), record("shapes")],
        log=lambda k, v, **kw: logged.__setitem__(k, v),
    )
    cb = ReasoningMetrics(meteor=False, table_rows=0, check_generalist=False)
    cb._score(SimpleNamespace(sanity_checking=False, is_global_zero=True, logger=None), module, "val")
    assert logged["val/slow/shapes/token_acc"] == 0.0 and logged["val/slow/shapes/exact_match"] == 0.0
    assert not any(k.startswith("val/slow/shapes/") and k.endswith(("bleu4", "cider")) for k in logged)
    assert logged["val/shapes/bleu4"] > 0.99  # the same text on a fast record is scored
