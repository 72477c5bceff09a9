"""Pure algorithms on arrays: they run on field logs as well as on the twin's recordings."""
