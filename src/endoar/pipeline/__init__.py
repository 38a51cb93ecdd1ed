"""The live AR chain, assembled once (`chain.ARPipeline` of the `stages`), fed by one `runner.Runner` on a simulated
or the wall clock (`clock`), built for the twin or devices by `build`, with its `sinks` (records: `endoar.streams`,
MCAP: `endoar.io.mcap`; docs/architecture.md, "The live chain")."""
