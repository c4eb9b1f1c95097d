"""The ``cnmprep`` command line: one module per command, thin over the library."""
