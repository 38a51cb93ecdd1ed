"""The live pipeline: pose synchronisation, the threaded runner, the live assemblies (records: `endoar.streams`, MCAP: `endoar.io.mcap`)."""
