"""Query-relevant subgraphs: G-Retriever's Prize-Collecting Steiner Tree per graph, through PyG.

Node and edge prizes come from the cosine similarity between the question's text embedding and the
label embeddings (the same text encoder); PyG's ``retrieval_via_pcst`` solves the PCST with
``pcst_fast``. The kept subgraph is re-encoded (Laplacian PE) and replaces the graph
(``retrieval.*``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from dygenc.data.embeddings import LabelTable, laplacian_pe
from dygenc.data.graphs import Frame, Graph
from dygenc.data.shards import QuestionSample
from dygenc.params import RetrievalParams


@dataclass
class RetrievalStats:
    nodes_before: int = 0
    nodes_after: int = 0
    edges_before: int = 0
    edges_after: int = 0

    def add(self, before: Graph, after: Graph) -> None:
        self.nodes_before += len(before.nodes)
        self.nodes_after += len(after.nodes)
        self.edges_before += len(before.edges)
        self.edges_after += len(after.edges)

    def to_json(self) -> dict:
        return {
            **self.__dict__,
            "nodes_kept": self.nodes_after / max(1, self.nodes_before),
            "edges_kept": self.edges_after / max(1, self.edges_before),
        }


def retrieve_subgraph(graph: Graph, question: torch.Tensor, table: LabelTable, params: RetrievalParams) -> Graph:
    """The PCST subgraph of one graph for a question embedding [D] (graphs without edges are kept)."""
    import pandas as pd
    from torch_geometric.data import Data
    from torch_geometric.llm.utils.backend_utils import retrieval_via_pcst

    if not graph.edges:
        return graph
    data = Data(
        x=table.vectors[table.rows(graph.nodes)],
        edge_index=torch.tensor([[s for s, _, _ in graph.edges], [t for _, t, _ in graph.edges]], dtype=torch.long),
        edge_attr=table.vectors[table.rows([label for _, _, label in graph.edges])],
        num_nodes=len(graph.nodes),
    )
    data.node_idx = np.arange(len(graph.nodes))
    data.edge_idx = np.arange(len(graph.edges))
    nodes = pd.DataFrame({"node_id": range(len(graph.nodes)), "node_attr": list(graph.nodes)})
    edges = pd.DataFrame(
        {
            "src": [s for s, _, _ in graph.edges],
            "edge_attr": [e for _, _, e in graph.edges],
            "dst": [t for _, t, _ in graph.edges],
        }
    )
    sub, _ = retrieval_via_pcst(
        data, question, nodes, edges, topk=params.topk, topk_e=params.topk_e, cost_e=params.cost_e
    )
    kept_nodes = [int(i) for i in np.atleast_1d(sub.node_idx)]
    kept_edges = {int(i) for i in np.atleast_1d(sub.edge_idx)}
    position = {old: new for new, old in enumerate(kept_nodes)}
    return Graph(
        nodes=tuple(graph.nodes[i] for i in kept_nodes),
        edges=tuple(
            (position[s], position[t], label)
            for i, (s, t, label) in enumerate(graph.edges)
            if i in kept_edges and s in position and t in position
        ),
    )


def retrieve(sample: QuestionSample, table: LabelTable, params: RetrievalParams, stats: RetrievalStats | None = None):
    """The question's graph sequence reduced to query-relevant subgraphs (times unchanged)."""
    question = table.vectors[table.index[sample.question.question]]
    frames, pes = [], []
    k = sample.lap_pe[0].shape[1] if sample.lap_pe else 4
    for frame in sample.frames:
        sub = retrieve_subgraph(frame.graph, question, table, params)
        if stats is not None:
            stats.add(frame.graph, sub)
        frames.append(Frame(frame.frame_id, frame.t, sub))
        pes.append(laplacian_pe(sub, k))
    return replace(sample, frames=frames, lap_pe=pes)
