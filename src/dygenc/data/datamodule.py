"""LightningDataModule: prepared shards + embedding table -> batches of questions with their graphs."""

from __future__ import annotations

import functools
import itertools
from pathlib import Path

import lightning as L
from torch.utils.data import DataLoader

from dygenc.data.batch import GraphBatch, GraphCollator
from dygenc.data.embeddings import LabelTable
from dygenc.data.shards import QuestionSample, QuestionStream


class DyGEncDataModule(L.LightningDataModule):
    """Streams the train split shuffled (a new order every epoch) and the validation split in order.

    Use with ``Trainer(reload_dataloaders_every_n_epochs=1)`` so that each epoch gets its own shuffle.
    """

    def __init__(
        self,
        shards: str | Path,
        embeddings: str | Path,
        batch_size: int,
        max_graphs: int,
        with_text: bool = False,
        train_split: str = "train",
        val_split: str = "val",
        shuffle_buffer: int = 2000,
        seed: int = 0,
        num_workers: int = 0,
        flip_pe_signs: bool = False,
    ) -> None:
        super().__init__()
        self.shards = str(shards).rstrip("/")
        self.embeddings = Path(embeddings)
        self.batch_size = batch_size
        self.max_graphs = max_graphs
        self.with_text = with_text
        self.train_split = train_split
        self.val_split = val_split
        self.shuffle_buffer = shuffle_buffer
        self.seed = seed
        self.num_workers = num_workers
        self.flip_pe_signs = flip_pe_signs
        self.table: LabelTable | None = None
        self.collate: GraphCollator | None = None
        self.train_collate: GraphCollator | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.table is None:
            self.table = LabelTable.load(self.embeddings)
            self.collate = GraphCollator(self.table, self.max_graphs, self.with_text)
            self.train_collate = GraphCollator(self.table, self.max_graphs, self.with_text, self.flip_pe_signs)

    @functools.cached_property
    def feature_dim(self) -> int:
        """Width of the node features: text embedding + Laplacian PE."""
        self.setup()
        sample = next(iter(self.stream(self.train_split)))
        return self.table.dim + sample.lap_pe[0].shape[1]

    def stream(self, split: str, shuffle: int = 0, epoch: int = 0) -> QuestionStream:
        return QuestionStream(f"{self.shards}/{split}", shuffle=shuffle, seed=self.seed + epoch)

    def _loader(self, dataset, collate) -> DataLoader:
        return DataLoader(dataset, batch_size=self.batch_size, collate_fn=collate, num_workers=self.num_workers)

    def train_dataloader(self) -> DataLoader:
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        return self._loader(self.stream(self.train_split, self.shuffle_buffer, epoch), self.train_collate)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.stream(self.val_split), self.collate)

    def questions(self, split: str, limit: int | None = None) -> list[QuestionSample]:
        """The first ``limit`` questions of a split, in shard order (a fixed subset)."""
        return list(itertools.islice(self.stream(split), limit))

    def batches(self, samples: list[QuestionSample], batch_size: int | None = None) -> list[GraphBatch]:
        self.setup()
        size = batch_size or self.batch_size
        return [self.collate(samples[i : i + size]) for i in range(0, len(samples), size)]
