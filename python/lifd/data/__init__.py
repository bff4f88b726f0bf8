"""Data: the episode store (:mod:`lifd.data.store`)."""

from lifd.data.store import Episode, EpisodeStore, Field, Windows

__all__ = ["Episode", "EpisodeStore", "Field", "Windows"]
