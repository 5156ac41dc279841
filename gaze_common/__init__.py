"""Small pieces both packages share: the root of the error hierarchy and the command-line glue."""
