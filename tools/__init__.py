"""Scripts that know both packages (cnmprep and cnmnet): the demo and the CLI reference. Nothing imports them."""
