"""The ``cnmnet`` command line."""
