"""argparse types of the ``drarl`` command that check paths before any work is done.

Each returns the user's text unchanged (commands keep their ``str`` arguments) or raises
``argparse.ArgumentTypeError`` with a message naming the user's path: an output path that
cannot be written is reported at once, not after a simulation, and never as the hidden
temporary file the write would have used.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def existing_file(text: str) -> Path:
    """An input file that exists (a folder is refused)."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"not a file: {text}")
    return path


def existing_dir(text: str) -> Path:
    """An input folder that exists."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"no such folder: {text}")
    return path


def _writable(folder: Path, text: str) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot write into {folder} (for {text})")


def output_file(text: str) -> str:
    """A file to write: its folder exists and is writable, and it is not itself a folder."""
    if not text:
        raise argparse.ArgumentTypeError("expected a file name, got ''")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder (expected a file name)")
    parent = path.parent
    if not parent.is_dir():
        what = "not a folder" if parent.exists() else "no such folder"
        raise argparse.ArgumentTypeError(f"{what}: {parent} (for {text})")
    _writable(parent, text)
    return text


def output_dir(text: str) -> str:
    """A folder to write into (made if missing): not an existing file, under a writable folder."""
    if not text:
        raise argparse.ArgumentTypeError("expected a folder name, got ''")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    ancestor = path
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise argparse.ArgumentTypeError(f"not a folder: {ancestor} (for {text})")
    _writable(ancestor, text)
    return text
