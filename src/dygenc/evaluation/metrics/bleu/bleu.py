"""Corpus BLEU as a local `evaluate` module (no hub access): NLTK's corpus_bleu over lower-cased
whitespace tokens, with add-one smoothing so that short answers score above zero."""

import datasets
import evaluate
from nltk.translate.bleu_score import SmoothingFunction, corpus_bleu

_DESCRIPTION = "Corpus-level BLEU (Papineni et al., 2002) of predictions against one or more references."
_KWARGS = """
predictions: list of str.
references: list of str, or list of lists of str (several references per prediction).
max_order: highest n-gram order (default 4).
Returns {"bleu": float in [0, 1]}.
"""


class Bleu(evaluate.Metric):
    def _info(self):
        return evaluate.MetricInfo(
            description=_DESCRIPTION,
            citation="Papineni et al., BLEU: a Method for Automatic Evaluation of Machine Translation, ACL 2002",
            inputs_description=_KWARGS,
            features=[
                datasets.Features({"predictions": datasets.Value("string"),
                                   "references": datasets.Sequence(datasets.Value("string"))}),
                datasets.Features({"predictions": datasets.Value("string"), "references": datasets.Value("string")}),
            ],
        )

    def _compute(self, predictions, references, max_order=4):
        refs = [[r.lower().split() for r in (ref if isinstance(ref, list) else [ref])] for ref in references]
        hyps = [p.lower().split() for p in predictions]
        weights = tuple(1.0 / max_order for _ in range(max_order))
        return {"bleu": float(corpus_bleu(refs, hyps, weights=weights, smoothing_function=SmoothingFunction().method1))}
