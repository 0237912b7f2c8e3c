"""The benchmarks' command lines: ``--help`` from the script's docstring, and a bad flag ends in
one line (``SCRIPT: error: ...``) and exit 2, before any figure is measured."""

from __future__ import annotations

import argparse


class BenchmarkParser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def parser_for(doc: str) -> BenchmarkParser:
    """A parser whose description is the first line of the benchmark's docstring ``doc``."""
    return BenchmarkParser(description=doc.splitlines()[0])
