"""The on-disk index: build it (`build.main`), load it (`Index.load`), own it for writing (`writer_lock`)."""

from .live import writer_lock
from .loaded import Index

__all__ = ["Index", "writer_lock"]
