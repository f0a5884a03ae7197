# Action chunking (paper Sec. 2): a chunk of H actions, s executed per chunk, N Euler steps per sample.
# N reaches every sampler: teacher banks, every proposer, the alignment's VLA samples, latency.
H: 50                             # chunk length (paper: 50 for RoboMimic and LIBERO)
s: 10                             # actions executed per chunk
N: 10                             # Euler steps
