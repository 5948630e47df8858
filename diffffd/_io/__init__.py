"""File input and output. Only this package (and :mod:`diffffd._cli`) touches files."""
