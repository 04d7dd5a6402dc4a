"""The on-disk index: build it (`build.main`), load it (`Index.load`)."""

from .loaded import Index

__all__ = ["Index"]
