"""Job kinds that ship with matacq. Each module of the pipeline registers its own here."""

from __future__ import annotations
