# The paper's illustrative example (fig:guidance_weight_2d): a 2-D mixture of three Gaussians,
# conditioned on the component index, trained with FM-OT and p_uncond = 0.2.
#   gf fit -c configs/toy2d.yaml
#   gf sample --ckpt runs/toy2d/checkpoints --guidance 1,2,3,4
# One line switches the method:
#   FM-CS: the `scheduler:` line (or --model.init_args.scheduler gf.paths.CosineScheduler)
#   DDPM:  the `model: class_path:` line -> gf.diffusion.DiffusionModule (eps prediction, VP scheduler by
#          default); configs/toy2d_ddpm.yaml is that config (also sampling with ddpm, 50 steps). On the command
#          line, --model.class_path gf.diffusion.DiffusionModule keeps this config's init_args that the new class
#          takes (the net with its ${...}; sampling with midpoint: the probability-flow ODE); it still writes to
#          runs/toy2d unless --trainer.default_root_dir says otherwise.
seed_everything: 0
trainer:
  default_root_dir: runs/toy2d
  max_steps: 3000
  max_epochs: -1
  accelerator: auto
  devices: 1
  log_every_n_steps: 50
  val_check_interval: 1000
  check_val_every_n_epoch: null
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: ${...default_root_dir}
      name: logs
  callbacks:
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.999
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
        every_n_train_steps: 1000
        save_top_k: -1
    - class_path: gf.callbacks.SamplesWriter  # used by `gf predict`
model:
  class_path: gf.module.GuidedFlowModule
  init_args:
    net:
      class_path: gf.nets.MLPVelocityNet
      init_args:
        dim: 2
        num_classes: ${.....data.init_args.num_components}
        width: 128
        depth: 3
    scheduler: null  # FM-OT (gf.paths.CondOTScheduler); DiffusionModule's default is gf.paths.VPScheduler
    p_uncond: 0.2
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
    data_shape: [2]
    sampling: {solver: midpoint, steps: 20}
data:
  class_path: datamodules.toy2d.Toy2DMixtureDataModule
  init_args:
    num_components: 3
    radius: 1.0
    std: 0.35
    num_train: 20000
    num_val: 2000
    batch_size: 256
    seed: 0
