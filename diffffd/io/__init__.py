"""File input and output. Only this package (and :mod:`diffffd.cli`) touches files."""
