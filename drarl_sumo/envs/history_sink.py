"""Writes every finished episode of an env into the history (the paper's data ``D``)."""

from __future__ import annotations

from pathlib import Path

from drarl_sumo.envs.traffic import EpisodeRecord
from drarl_sumo.history import Episode, HistoryReader, HistoryWriter


class HistorySink:
    """``on_episode_end`` callback of :class:`~drarl_sumo.envs.traffic.TrafficEnv`.

    One sink per worker process (its own shard files). Episode numbers continue after the ones
    this worker already wrote into ``root`` (a resumed run appends, it never overwrites).

    Args:
        root: history folder.
        worker: worker number of this process.
        episodes_per_shard: episodes per shard file.
    """

    def __init__(self, root: Path, *, worker: int = 0, episodes_per_shard: int = 50) -> None:
        self.root = Path(root)
        self.worker = worker
        self._writer = HistoryWriter(self.root, worker=worker, episodes_per_shard=episodes_per_shard)
        self._next = 0
        if self.root.is_dir() and any(self.root.glob("index-w*.jsonl")):
            mine = [e["episode"] for e in HistoryReader(self.root).index if e["worker"] == worker]
            self._next = max(mine, default=-1) + 1

    def __call__(self, rec: EpisodeRecord) -> None:
        self._writer.add(
            Episode(
                episode=self._next,
                net=rec.net,
                seed=rec.seed,
                worker=self.worker,
                dt=rec.dt,
                t0=rec.t0,
                ego=rec.ego,
                objects=rec.recorder.objects(),
                outcome=rec.outcome,
            )
        )
        self._next += 1

    def close(self) -> None:
        """Write the buffered episodes (a partial shard)."""
        self._writer.close()
