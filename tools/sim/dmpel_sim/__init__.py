"""dmpel-sim: offline LIBERO demonstrations from scripted experts."""

__version__ = "0.1.0"
