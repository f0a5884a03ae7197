# The resolver's architecture (paper App. C: an MLP on frozen VLA features, widths 754-512-256).
hidden: [754, 512, 256]
