"""Reference-model data: the clinical landmark vertex indices of the MakeHuman HM08 topology."""
