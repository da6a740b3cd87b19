"""dygenc: question answering over sequences of textual scene graphs (DyGEnc)."""

__version__ = "0.1.0"
