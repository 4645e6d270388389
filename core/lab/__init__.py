"""The lab: data preparation, training, evaluation, metrics, benchmarks and the
synthetic speaker.  Not shipped in the extension zip; it builds on the runtime
(`core/`), never the other way round.
"""
