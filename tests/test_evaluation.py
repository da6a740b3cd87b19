import json

import pytest

from dygenc.data.graphs import Graph, answer_matches
from dygenc.evaluation.metrics import accuracy_by_type, agqa_table, mark, star_table, text_metrics


def test_accuracy_rule_normalizes_and_needs_whole_words():
    assert answer_matches("The closet/cabinet.", "closet/cabinet")
    assert answer_matches("I think it was the BOOK!", "The book.")
    assert answer_matches("Put down the book.", "put down book")
    assert not answer_matches("The doorway.", "door")
    assert not answer_matches("cabinet", "closet/cabinet")
    assert not answer_matches("anything", None)


def records(rows):
    return mark([{"prediction": p, "answer": a, "type": t, "categories": c} for p, a, t, c in rows])


def test_star_table_by_type_and_question_weighted_average():
    table = star_table(
        records(
            [
                ("the cup", "cup", "Interaction", {}),
                ("a box", "cup", "Interaction", {}),
                ("door", "door", "Sequence", {}),
                ("bed", "bed", "Sequence", {}),
                ("bed", "sofa", "Sequence", {}),
                ("x", "y", "Feasibility", {}),
            ]
        )
    )
    assert list(table) == ["Interaction", "Sequence", "Feasibility", "Average"]
    assert table["Interaction"] == 0.5 and table["Sequence"] == pytest.approx(2 / 3)
    assert table["Feasibility"] == 0.0 and table["Average"] == pytest.approx(3 / 6)


def test_template_tables_split_the_types_by_star_question_template():
    from dygenc.evaluation.metrics import template_tables

    rows = records(
        [("door", "door", "Sequence", {}), ("bed", "sofa", "Sequence", {}), ("cup", "cup", "Interaction", {})]
    )
    for row, question_id in zip(rows, ["Sequence_T1_1", "Sequence_T3_7", "Interaction_T1_2"]):
        row["question_id"] = question_id
    table = template_tables(rows)
    assert table["accuracy"] == {"Interaction_T1": 1.0, "Sequence_T1": 1.0, "Sequence_T3": 0.0}
    assert template_tables([{**r, "question_id": "q1"} for r in rows]) == {}  # ids that name no template


def test_agqa_table_counts_a_question_in_every_category_it_lists():
    rows = records(
        [
            (
                "yes",
                "yes",
                "binary",
                {
                    "global": ["exists", "obj-rel"],
                    "semantic": ["object"],
                    "structural": ["verify"],
                    "ans_type": ["binary"],
                },
            ),
            (
                "no",
                "yes",
                "binary",
                {
                    "global": ["exists"],
                    "semantic": ["relation"],
                    "structural": ["verify"],
                    "ans_type": ["binary"],
                    "novel_comp": ["novel composition"],
                },
            ),
            (
                "a cup",
                "cup",
                "open",
                {
                    "global": ["obj-rel", "sequencing"],
                    "semantic": ["object"],
                    "structural": ["query"],
                    "ans_type": ["open"],
                },
            ),
        ]
    )
    table = agqa_table(rows)
    assert table["global"] == {"obj-rel": 1.0, "sequencing": 1.0, "exists": 0.5}
    assert list(table["global"]) == ["obj-rel", "sequencing", "exists"]  # paper column order
    assert table["semantic"] == {"object": 1.0, "relation": 0.0}
    assert table["structural"] == {"query": 1.0, "verify": 0.5}
    assert table["ans_type"] == {"binary": 0.5, "open": 1.0}
    assert table["novel_comp"] == {"novel composition": 0.0}
    assert table["all"] == pytest.approx(2 / 3)
    assert accuracy_by_type(rows) == table


def test_local_evaluate_modules_work_offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    same = text_metrics(
        ["the cup is on the table", "open the door"],
        ["the cup is on the table", "open the door"],
        "sentence-transformers/all-MiniLM-L6-v2",
    )
    assert same["bleu"] == pytest.approx(1.0)
    assert same["meteor"] > 0.95 and same["bertscore"] > 0.99
    different = text_metrics(["a red bicycle"], ["the cup is on the table"], "sentence-transformers/all-MiniLM-L6-v2")
    assert different["bleu"] < 0.2 and different["meteor"] < 0.2 and different["bertscore"] < same["bertscore"]


def test_pcst_retrieval_keeps_the_query_relevant_nodes(tmp_path):
    from dygenc.data.embeddings import Embedder, LabelTable
    from dygenc.params import RetrievalParams
    from dygenc.retrieval import retrieve_subgraph

    graph = Graph(
        nodes=("person", "refrigerator", "table", "window", "shoe", "pillow", "lamp"),
        edges=(
            (0, 1, "opening"),
            (0, 2, "near"),
            (2, 3, "beside"),
            (3, 4, "under"),
            (4, 5, "beside"),
            (5, 6, "beside"),
        ),
    )
    question = "Which appliance did the person open, the refrigerator?"
    texts = list(graph.nodes) + [e for _, _, e in graph.edges] + [question]
    embedder = Embedder("sentence-transformers/all-MiniLM-L6-v2", "float64", tmp_path)
    table = LabelTable(embedder.encoder_name, list(dict.fromkeys(texts)), embedder.embed(list(dict.fromkeys(texts))))
    q = table.vectors[table.index[question]]
    sub = retrieve_subgraph(graph, q, table, RetrievalParams(enabled=True, topk=2, topk_e=1, cost_e=0.5))
    assert {"person", "refrigerator"} <= set(sub.nodes)
    assert len(sub.nodes) < len(graph.nodes)
    assert ("person", "refrigerator", "opening") in {(sub.nodes[s], sub.nodes[t], e) for s, t, e in sub.edges}


def test_shuffled_graphs_never_pair_a_question_with_its_own_episode(prepared):
    from conftest import SampleData

    from dygenc.evaluation.passes import shuffled_graphs

    samples = SampleData(prepared).questions("val")
    shuffled = shuffled_graphs(samples, seed=3)
    by_frames = {id(s.frames): s.episode_id for s in samples}
    assert [s.question.question_id for s in shuffled] == [s.question.question_id for s in samples]
    assert all(by_frames[id(new.frames)] != old.episode_id for new, old in zip(shuffled, samples))


def test_evaluate_stage_writes_metrics_predictions_and_plots(prepared, tiny_params, tmp_path, monkeypatch):
    from conftest import save_untrained_model

    from dygenc.stages import evaluate

    monkeypatch.chdir(tmp_path)
    tiny_params.mlflow.tracking_uri = f"sqlite:///{tmp_path}/mlflow.db"
    save_untrained_model(tmp_path / "model", tiny_params, prepared)
    tiny_params.evaluate.max_new_tokens = 3
    result = evaluate.run(
        tiny_params,
        str(tmp_path / "model"),
        str(prepared["shards"]),
        str(prepared["embeddings"]),
        str(tmp_path / "eval"),
        str(tmp_path / "metrics" / "eval.json"),
        str(tmp_path / "plots"),
        summary=str(tmp_path / "metrics" / "summary.json"),
        log=lambda *_: None,
    )
    saved = json.loads((tmp_path / "metrics" / "eval.json").read_text())
    assert saved == json.loads(json.dumps(result))
    novel_splits = [
        "test_novel_rooms",
        "test_novel_objects",
        "test_novel_verbs",
        "val_novel_objects",
        "val_novel_verbs",
    ]
    splits = ["test", *novel_splits[:3], "val", *novel_splits[3:]]
    assert saved["split"] == "test" and saved["splits"] == splits
    test, val = saved["test"], saved["val"]
    for key in ("metrics", "by_type", "shuffled_graphs", "n_questions", "llm_input_tokens", "text", "retrieval"):
        assert key in test, key
    assert {"bleu", "meteor", "bertscore"} <= set(test["text"])
    assert "retrieval" not in val and "text" not in val  # on the reported split only
    four = {"accuracy", "exact_match", "multiple_choice_accuracy", "hedged"}
    novel = [saved[s] for s in novel_splits]
    for block in (test, val, *novel):
        assert four <= set(block["metrics"]) and four <= set(block["shuffled_graphs"]["metrics"])
        assert set(block["by_type"]) == four and set(block["shuffled_graphs"]["by_type"]) == four
        assert set(block["by_type"]["accuracy"]) >= {"Average"}
        assert set(block["by_template"]) == {"accuracy", "multiple_choice_accuracy"}
        assert block["chance_multiple_choice"] == pytest.approx(0.25)  # four choices a question
    assert test["n_questions"] == 24 and val["n_questions"] == 24 and test["question_set"] != val["question_set"]
    assert test["llm_input_tokens"]["graph"] == 2 + 2  # k soft tokens + <graph> and </graph>
    assert test["llm_input_tokens"]["full_text"] > 50
    assert 0 <= test["retrieval"]["nodes_kept"] <= 1
    assert [b["n_questions"] for b in novel] == [16] * 5
    for block in (test, val, *novel):
        assert block["grounding"]["enabled"] is True  # params.yaml grounds the answers it reports
        assert block["grounding"]["accuracy_grounded"] == block["metrics"]["accuracy"]
    lines = [json.loads(line) for line in (tmp_path / "eval" / "predictions.jsonl").read_text().splitlines()]
    assert len(lines) == 128 and {"prediction", "answer", "correct", "exact", "hedged", "type"} <= set(lines[0])
    assert {r["split"] for r in lines} == set(splits)
    assert all(r["mc_choice"] in r["choices"] for r in lines)
    assert all(r["prediction"] == r["generated"] for r in lines)  # grounding is off: reported, not applied
    assert all((r["grounded_label"] is None) == (not r["generated"].strip(" .!?,;:")) for r in lines)
    assert json.loads((tmp_path / "plots" / "accuracy_by_type.json").read_text())
    assert test["compression"] == pytest.approx(
        test["llm_input_tokens"]["graph"] / test["llm_input_tokens"]["full_text"]
    )
    summary = json.loads((tmp_path / "metrics" / "summary.json").read_text())
    # the headline rounds each figure to four places, so that `dvc metrics show` stays narrow
    assert summary["accuracy"] == round(test["metrics"]["accuracy"], 4)
    assert summary["mc_acc"] == round(test["metrics"]["multiple_choice_accuracy"], 4)
    assert {"shuffled", "eval_s", "train_s"} <= set(summary)
    assert summary["rooms"] == round(saved["test_novel_rooms"]["metrics"]["accuracy"], 4)
    assert summary["novel_obj"] == round(saved["test_novel_objects"]["metrics"]["accuracy"], 4)
    assert summary["novel_verb"] == round(saved["test_novel_verbs"]["metrics"]["accuracy"], 4)


def test_metrics_of_a_record():
    from dygenc.evaluation.metrics import metric_means, tables

    rows = mark(
        [
            {
                "prediction": "the cup",
                "answer": "cup",
                "type": "Interaction",
                "choices": ["cup", "box"],
                "mc_choice": "cup",
            },
            {
                "prediction": "cup or box",
                "answer": "box",
                "type": "Interaction",
                "choices": ["cup", "box"],
                "mc_choice": "cup",
            },
            {"prediction": "bed", "answer": "sofa", "type": "Sequence", "choices": [], "mc_choice": None},
        ]
    )
    assert [(r["correct"], r["exact"], r["hedged"]) for r in rows] == [
        (True, True, False),
        (True, False, True),
        (False, False, False),
    ]
    assert [r.get("mc_correct") for r in rows] == [True, False, None]
    scored = metric_means([{**r, "answer_tokens": 2} for r in rows])
    assert scored["accuracy"] == pytest.approx(2 / 3) and scored["exact_match"] == pytest.approx(1 / 3)
    assert scored["multiple_choice_accuracy"] == 0.5 and scored["hedged"] == pytest.approx(1 / 3)
    assert tables(rows)["exact_match"]["Interaction"] == 0.5


def test_multiple_choice_adds_the_graph_paths_attention_on_the_label_a_choice_names():
    """Weight 0 is STAR's protocol (the best mean log-likelihood); at weight 1 a choice naming the
    label the question's node attention fell on overtakes a slightly likelier one."""
    from types import SimpleNamespace

    import torch

    from dygenc.answering import choice_scores
    from dygenc.data.graphs import Frame
    from dygenc.grounding import LabelAttention

    frames = [Frame("1", 0.0, Graph(("person", "cup", "kettle", "box"), ((0, 2, "holding"),)))]
    choices = [["The cup.", "The kettle.", "The box."], ["Took kettle.", "Took box."]]
    samples = [SimpleNamespace(frames=frames, question=SimpleNamespace(choices=c)) for c in choices]
    batch = SimpleNamespace(size=2, choice_tokens=SimpleNamespace(question_of=torch.tensor([0, 0, 0, 1, 1])))
    model = SimpleNamespace(choice_logprobs=lambda batch, prefix: torch.tensor([-1.0, -1.2, -3.0, -0.5, -0.6]))
    shares = [LabelAttention({"cup": {0: 0.1}, "kettle": {0: 0.5}, "box": {0: 0.0}}), LabelAttention({"box": {0: 0.2}})]
    assert choice_scores(model, batch, None, samples, shares, 0.0) == [0, 0]
    assert choice_scores(model, batch, None, samples, shares, 1.0) == [1, 1]
    assert choice_scores(model, batch, None, samples, None, 1.0) == [0, 0]  # no attention: the LLM alone


def test_figures_for_a_run_the_store_lacks_stay_in_the_files(tiny_params, tmp_path):
    """A model trained elsewhere, or evaluated into a store of its own: nothing to log into."""
    from dygenc.stages.evaluate import log_to_mlflow

    tiny_params.mlflow.tracking_uri = f"sqlite:///{tmp_path}/mlflow.db"
    said = []
    result = {"mlflow_run_id": "0123456789abcdef", "split": "test"}
    log_to_mlflow(tiny_params, result, str(tmp_path / "eval.json"), tmp_path / "p.jsonl", "shards", "star", said.append)
    assert said == [
        f"evaluate: sqlite:///{tmp_path}/mlflow.db has no run 0123456789abcdef (the model's training run): the figures are in the files alone"
    ]
