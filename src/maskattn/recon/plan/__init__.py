"""What a run is made of before any network runs: the chunk plan, the frame source, the mask source."""
