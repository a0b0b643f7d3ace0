"""Pure core: arrays in, arrays out. No sockets, clocks or files below this package."""
