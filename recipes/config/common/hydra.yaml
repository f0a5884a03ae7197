# hydra's own folders inside out_root: nothing is written to the working directory.
run:
  dir: ${out_root}/hydra/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${out_root}/multirun/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
