"""The daemon (`qtsd run`): the fixed-period loop and what touches the world around it."""
