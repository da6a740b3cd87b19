"""LightningDataModule: prepared shards + embedding table -> batches of questions with their graphs."""

from __future__ import annotations

import itertools

import lightning as L
from torch.utils.data import DataLoader

from dygenc.data.batch import Batch, Collator
from dygenc.data.shards import QuestionSample, QuestionStream


class DyGEncDataModule(L.LightningDataModule):
    """Streams the train split shuffled (a new order every epoch; whole episodes with
    ``episode_batches``) and the validation split in order, collated by the stage's own collators
    (what a batch holds depends on the stage).

    Use with ``Trainer(reload_dataloaders_every_n_epochs=1)`` so that each epoch gets its own shuffle.
    Under data parallelism each rank streams its share of the trainer's ``global_rank`` /
    ``world_size`` (see :class:`QuestionStream`): the same order on every rank, padded in training so
    that every rank takes the same number of steps, disjoint in validation so that the metrics, summed
    over the ranks, are those of the whole split.
    """

    def __init__(
        self,
        shards: str,
        *,
        batch_size: int,
        train_collate: Collator,
        val_collate: Collator,
        shuffle_buffer: int,
        seed: int,
        num_workers: int,
        episode_batches: bool,
        train_split: str = "train",
        val_split: str = "val",
    ) -> None:
        super().__init__()
        self.shards = str(shards).rstrip("/")
        self.batch_size = batch_size
        self.train_collate = train_collate
        self.val_collate = val_collate
        self.shuffle_buffer = shuffle_buffer
        self.episode_batches = episode_batches
        self.seed = seed
        self.num_workers = num_workers
        self.train_split = train_split
        self.val_split = val_split

    def stream(
        self, split: str, shuffle: int = 0, epoch: int = 0, *, shared: bool = False, pad: bool = False
    ) -> QuestionStream:
        """A split in this epoch's order: whole, or (``shared``) this rank's share of it."""
        rank, world_size = (self.trainer.global_rank, self.trainer.world_size) if shared and self.trainer else (0, 1)
        return QuestionStream(
            f"{self.shards}/{split}",
            shuffle,
            self.seed + epoch,
            by_episode=self.episode_batches,
            rank=rank,
            world_size=world_size,
            pad=pad,
        )

    def loader(self, dataset: QuestionStream, collate: Collator) -> DataLoader:
        return DataLoader(dataset, batch_size=self.batch_size, collate_fn=collate, num_workers=self.num_workers)

    def train_dataloader(self) -> DataLoader:
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        stream = self.stream(self.train_split, self.shuffle_buffer, epoch, shared=True, pad=True)
        return self.loader(stream, self.train_collate)

    def val_dataloader(self) -> DataLoader:
        return self.loader(self.stream(self.val_split, shared=True), self.val_collate)

    def questions(self, split: str, limit: int | None = None) -> list[QuestionSample]:
        """The first ``limit`` questions of a split, in shard order (a fixed subset)."""
        return list(itertools.islice(self.stream(split), limit))


def batches(samples: list[QuestionSample], collate: Collator, batch_size: int) -> list[Batch]:
    """Fixed batches of a list of questions, in order."""
    return [collate(samples[i : i + batch_size]) for i in range(0, len(samples), batch_size)]
