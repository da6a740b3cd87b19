import numpy as np
import pytest

from dygenc.data import embeddings
from dygenc.data.embeddings import Embedder, LabelTable, laplacian_pe
from dygenc.data.graphs import Graph


class CountingEncoder:
    """Stands in for the text encoder: records every string it is asked to encode."""

    seen: list = []

    def __init__(self, name, batch_size, dtype, device="cpu"):
        self.name, self.dim = name, 8

    def encode(self, texts):
        CountingEncoder.seen.extend(texts)
        return np.stack([np.full(8, len(t), dtype=np.float32) for t in texts])


def test_each_distinct_string_is_encoded_once_across_runs_and_keyed_by_encoder(tmp_path, monkeypatch):
    monkeypatch.setattr(embeddings, "TextEncoder", CountingEncoder)
    CountingEncoder.seen = []
    first = Embedder("enc-a", "float32", tmp_path)
    out = first.embed(["cup", "person", "cup", "holding"])
    assert out.shape == (4, 8) and np.array_equal(out[0], out[2])
    assert sorted(CountingEncoder.seen) == ["cup", "holding", "person"]
    assert (first.encoder_calls, first.texts_encoded) == (1, 3)

    again = Embedder("enc-a", "float32", tmp_path)  # a later run: everything comes from the cache
    assert np.array_equal(again.embed(["holding", "cup"]), out[[3, 0]])
    assert again.texts_encoded == 0 and len(CountingEncoder.seen) == 3

    other = Embedder("enc-b", "float32", tmp_path)  # another encoder never reuses enc-a's vectors
    other.embed(["cup"])
    assert other.texts_encoded == 1


def test_a_vector_does_not_depend_on_the_batch_it_was_computed_in():
    """What the cache already holds decides which strings share a batch; in float64 that changes no bit."""
    encoder = embeddings.TextEncoder("sentence-transformers/all-MiniLM-L6-v2", 256, "float64")
    texts = ["cup", "the person holds the cup", "closet/cabinet", "Which object was thrown by the person?"]
    together = encoder.encode(texts)
    assert together.dtype == np.float32
    assert np.array_equal(np.stack([encoder.encode([t])[0] for t in texts]), together)
    assert np.array_equal(encoder.encode(texts[::-1] + ["a much longer string about kettles"])[:4][::-1], together)


def test_packaged_minilm_loads_offline_and_embeds_meaningfully(tmp_path):
    embedder = Embedder("sentence-transformers/all-MiniLM-L6-v2", "float64", tmp_path)
    cup, glass, door = embedder.embed(["cup", "glass", "door"])
    assert cup.shape == (384,)
    assert np.linalg.norm(cup) == pytest.approx(1.0, abs=1e-4)
    assert float(cup @ glass) > float(cup @ door)


def test_label_table_round_trip(tmp_path):
    table = LabelTable("enc-a", ["a", "bb"], np.eye(2, 8, dtype=np.float32))
    table.save(tmp_path / "table")
    loaded = LabelTable.load(tmp_path / "table")
    assert loaded.texts == ["a", "bb"] and loaded.rows(["bb", "a"]) == [1, 0] and loaded.encoder == "enc-a"
    assert np.array_equal(loaded.vectors.numpy(), table.vectors.numpy())
    with pytest.raises(KeyError, match="'zz' has no embedding"):
        loaded.rows(["zz"])


def chain(n):
    return Graph(tuple(f"n{i}" for i in range(n)), tuple((i, i + 1, "r") for i in range(n - 1)))


def test_laplacian_pe_shape_padding_and_orthogonality():
    pe = laplacian_pe(chain(8), 4)
    assert pe.shape == (8, 4) and pe.dtype == np.float32
    assert np.allclose(pe.T @ pe, np.eye(4), atol=1e-5)  # orthonormal eigenvectors
    small = laplacian_pe(chain(3), 4)
    assert small.shape == (3, 4)
    assert np.abs(small[:, :2]).sum() > 0 and not small[:, 2:].any()  # zero-padded beyond n - 1
    assert not laplacian_pe(chain(1), 4).any()
    assert not laplacian_pe(Graph(("a", "b"), ()), 4).any()  # no edges: nothing to encode


def test_laplacian_pe_is_the_same_on_every_call_whatever_the_random_state():
    import torch

    graph = Graph(tuple("abcdef"), ((0, 1, "r"), (1, 2, "r"), (2, 3, "r"), (1, 4, "r"), (4, 5, "r")))
    first = laplacian_pe(graph, 4)
    for seed in range(8):
        torch.manual_seed(seed)
        np.random.seed(seed)
        assert np.array_equal(laplacian_pe(graph, 4), first)


def star(objects: int) -> Graph:
    """A person and the objects it relates to: an (objects - 1)-fold eigenvalue."""
    return Graph(("person", *(f"o{i}" for i in range(objects))), tuple((0, i + 1, "r") for i in range(objects)))


@pytest.mark.parametrize(
    "graph",
    [star(5), star(2), chain(8), Graph(tuple("abcdef"), ((0, 1, "r"), (0, 2, "r"), (3, 4, "r"), (3, 5, "r")))],
    ids=["star", "pair", "chain", "two stars"],
)
def test_laplacian_pe_does_not_depend_on_the_eigensolvers_basis(graph, monkeypatch):
    """Another LAPACK returns another basis of a degenerate eigenspace and other signs: here a
    random rotation within each eigenspace and random signs stand in for it. The stored bytes are
    the same."""
    expected = laplacian_pe(graph, 4)
    eigh = np.linalg.eigh
    rng = np.random.default_rng(0)

    def another_solver(matrix):
        values, vectors = eigh(matrix)
        vectors = vectors.copy()
        start = 0
        while start < len(values):
            stop = start + 1
            while stop < len(values) and values[stop] - values[stop - 1] < 1e-9:
                stop += 1
            rotation, _ = np.linalg.qr(rng.normal(size=(stop - start, stop - start)))
            vectors[:, start:stop] = vectors[:, start:stop] @ rotation * rng.choice([-1.0, 1.0], stop - start)
            start = stop
        return values + rng.normal(scale=1e-13, size=len(values)), vectors

    monkeypatch.setattr(np.linalg, "eigh", another_solver)
    for _ in range(5):
        pe = laplacian_pe(graph, 4)
        assert pe.tobytes() == expected.tobytes()
    assert np.allclose(pe.T @ pe, np.diag((np.abs(pe).sum(0) > 0).astype(float)), atol=1e-5)
