# The methods compared (rfd_torchrl/pipeline/methods.py); a size file may shorten the lists.
alignment: [rtc, ttrtc, paint, tss, rfd]
closed_loop: [naive, rtc, ttrtc, paint, rfd]
latency: rfd
students: [ttrtc, tss, rfd]       # students trained; a method evaluated with its own student needs it here
