# ImageNet-64 class-conditional DDPM (eps prediction, VP beta 0.1..20), the paper's tbl:imagenet_hp exactly:
#   channels 196 (ADM and Meta's flow_matching use 192; 196 needs 28 GroupNorm groups and 3 attention heads
#   of 64 channels, see gf/nets/unet.py), depth 3, channel multipliers 1,2,3,4, head channels 64, attention at
#   32,16,8, dropout 0.1, batch 2048 global, lr 1e-4 constant, 1e6 iterations, p_uncond 0.2, EMA.
# data.batch_size is per GPU: 8 GPUs x 256 = 2048 on one node; for N nodes keep 2048 global with
#   --trainer.num_nodes N --data.init_args.batch_size $((2048 / (8 * N)))
#   gf fit -c configs/imagenet64_ddpm.yaml --data.init_args.root /path/to/imagenet64
# For webdataset shards (tools/images_to_shards.py) replace the data block with
#   class_path: datamodules.shards.ShardImageDataModule, init_args: {shards: "dir/shard-{000000..000128}.tar"}  (129 shards from tools/images_to_shards.py --maxcount 10000)
seed_everything: 0
trainer:
  default_root_dir: runs/imagenet64_ddpm
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy: ddp
  precision: auto  # bf16-mixed on GPUs with bf16 (A100, H100), 32-true on those without (V100)
  max_steps: 1000000
  max_epochs: -1
  log_every_n_steps: 100
  val_check_interval: 10000
  check_val_every_n_epoch: null
  limit_val_batches: 20
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: ${...default_root_dir}
      name: logs
  callbacks:
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.9999
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
        every_n_train_steps: 20000
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
    - class_path: tasks.image.callbacks.FIDCallback  # val/fid: 1,000 samples vs 10,000 training images (EMA)
      init_args:
        every_n_steps: 50000
        num_samples: 1000
        guidance: [1.0, 1.5]
        sampling: {steps: 20}  # model.init_args.sampling (DDIM) with 20 steps: NFE 20
        ref_num: 10000  # the reference statistics are computed once, cached in default_root_dir/fid_refs
        weights: ema
model:
  class_path: gf.diffusion.DiffusionModule
  init_args:
    net:
      class_path: gf.nets.ADMUNet
      init_args:
        image_size: 64
        in_channels: 3
        model_channels: 196
        num_res_blocks: 3
        channel_mult: [1, 2, 3, 4]
        attention_resolutions: [32, 16, 8]
        num_head_channels: 64
        dropout: 0.1
        num_classes: 1000
    scheduler: null  # VP (DiffusionModule default)
    p_uncond: 0.2
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.0001
    lr_scheduler: null  # constant
    data_shape: [3, 64, 64]
    sampling:  # gf sample's default (a gf.sampling.SampleSpec's fields)
      solver: ddim  # deterministic DDIM; ddpm for ancestral sampling
      steps: 10
      clip_x1: 1.0  # clip the predicted image to the data range [-1, 1] in ddpm/ddim (Ho et al. 2020)
data:
  class_path: datamodules.imagenet64.ImageNet64DataModule
  init_args:
    root: data/imagenet64
    batch_size: 256
    num_workers: 8
