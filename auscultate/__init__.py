"""auscultate: the command line and package metadata."""
