# Class-conditional MNIST-5k, a one-step MeanFlow model (gf.training.meanflow; Geng et al. 2025) on FM-OT: the net of
# mnist_fmot.yaml with a second time (two_time: true), trained on the average velocity u(x, t, r) with training-time
# guidance omega (paper convention: 1 = none), sampled with 1, 2 or 4 jumps (solver meanflow).
#   gf fit -c configs/mnist_meanflow.yaml
#   gf evaluate --task image --ckpt runs/mnist_meanflow/checkpoints --solver meanflow --steps 1,2,4 --guidance 1,1.5
# Everything else (data, EMA, steps, learning rate, batch) is mnist_fmot.yaml's.
seed_everything: 0
trainer:
  default_root_dir: runs/mnist_meanflow
  max_steps: 2000
  # auto: bf16-mixed where the CPU/GPU runs bf16 natively (avx512_bf16/AMX: a 1.5x faster step than 32-true with the
  # same domain FD and class agreement), 32-true elsewhere (emulated bf16 is 10-20x slower); gf.precision
  precision: auto
  max_epochs: -1
  accelerator: auto
  devices: 1
  log_every_n_steps: 50
  val_check_interval: 500
  check_val_every_n_epoch: null
  limit_val_batches: 4
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: ${...default_root_dir}
      name: logs
  callbacks:
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.998
        # The same EMA for every method (FM-OT, FM-CS, DDPM): averaging starts at step 500, from the weights
        # of that step, so early checkpoints are not biased towards the zero-initialised output layers.
        # Lightning counts this step from 0: 499 is the 500th optimizer step, so the step-500 checkpoint and
        # validation already hold the EMA (with 500 they held the untrained initial copy).
        update_starting_at_step: 499
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
        every_n_train_steps: 500
        save_top_k: -1
    - class_path: tasks.image.callbacks.SampleGridCallback
      init_args:
        guidance: [1.0, 2.0, 3.0]
        every_n_steps: 1000
        per_class: 8  # samples per class and weight in the grid
        sampling: {steps: 2}  # model.init_args.sampling (meanflow) with 2 jumps: NFE 2
        num_classes: ${.....model.init_args.net.init_args.num_classes}
model:
  class_path: gf.module.GuidedFlowModule
  init_args:
    net:
      class_path: gf.nets.ADMUNet
      init_args:
        image_size: 32
        in_channels: 1
        model_channels: 16
        # 1 res block per level and no dropout: a 1.86x faster step than 2 blocks with dropout 0.1, with the same domain
        # FD and class agreement (bench/README.md "The main job"; the results tables used 2 and 0.1)
        num_res_blocks: 1
        channel_mult: [1, 2, 4]
        attention_resolutions: [8]
        num_head_channels: 32
        dropout: 0.0
        num_classes: 10
        two_time: true  # u(x, t, r): an interval embedding of h = r - t (gf.nets.base)
    scheduler: null  # FM-OT
    objective:
      class_path: gf.training.meanflow.MeanFlowObjective
      init_args:
        r_neq_t: 0.25  # Geng et al.: 25 % of the samples with r != t, the rest plain flow matching
        omega: 2.0  # training-time guidance (their eq. 13-16): w = 1 sampling is guided
        adaptive_p: 1.0  # the adaptive loss weight 1 / (e + c)^p (their p = 1)
    train_time: logit_normal:0.4:1.0  # their logit-normal(-0.4, 1) with time reversed (here t = 1 is data)
    p_uncond: 0.2
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.0005
    data_shape: [1, 32, 32]
    sampling: {solver: meanflow, steps: 1}
data:
  class_path: datamodules.images.MNISTDataModule
  init_args:
    batch_size: 64
    num_val: 500
    seed: 0
