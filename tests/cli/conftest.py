"""Shared by the piezocal tests: the figures a command draws, read back from the figure itself."""

import pytest


@pytest.fixture
def drawn(monkeypatch):
    """The figures piezocal writes, kept for reading back (each is still saved as its PNG)."""
    import piezod.plotting

    kept = []
    real_save = piezod.plotting.save

    def keep(fig, path):
        kept.append(fig)
        return real_save(fig, path)

    monkeypatch.setattr(piezod.plotting, "save", keep)
    return kept
