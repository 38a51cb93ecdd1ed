"""The live pipeline: records, synchronisation, the runner, recording and replay."""
