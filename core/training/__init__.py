"""Training a speaker's model: data preparation from videos and the four ANGIE stages.

Shipped in the extension (an editor trains from the sequencer); it imports the runtime
(`core/`) and never the lab.  The lab (`core/lab/`) evaluates, benchmarks and
synthesises, and trains the FGD feature autoencoder, which only the evaluation needs.
"""
