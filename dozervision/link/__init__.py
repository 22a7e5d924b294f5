"""The serial link to PC1: the wire protocol, its C header, the publisher and the PC1 emulator."""
