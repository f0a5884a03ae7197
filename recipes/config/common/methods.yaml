# The methods compared (rfd_torchrl/pipeline/methods.py); a size file may shorten the lists.
alignment: [rtc, ttrtc, paint, tss, rfd]
closed_loop: [naive, rtc, ttrtc, paint, rfd]
latency: rfd
students: [ttrtc, tss, rfd]       # students trained; a method evaluated with its own student needs it here
baselines: []                     # docs/baselines.md: some of [bid, bid_rfd, a2c2, a2c2_rfd], run where RFD+PR runs
