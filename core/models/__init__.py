"""ANGIE networks (torch): image models after MRAA, motion models after the paper."""
