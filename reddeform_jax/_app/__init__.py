"""What the command line shows: the demo scene and pictures."""
