"""The self-supervised monocular VO systems (SSM-VO): MonoDepth2 and SC-Depth.

Modules (import them directly; importing this package loads nothing heavy):

``layers``       conv blocks, camera geometry (backproject / project / inverse warp), pose parameterisations,
                 SSIM and smoothness helpers
``networks``     ResNet-18 encoders and the depth / pose decoders, with the published parameter names
``losses``       every loss term as a pure function
``checkpoints``  the published checkpoint layouts (MonoDepth2 folders, SC-Depth ``.pth.tar`` files)
``systems``      ``build_system(name, SystemConfig)``: the interface the trainer and the fine-tuner drive
``data``         training triplets of KITTI-layout sequences
``trainer``      the training loop shared by pre-training and fine-tuning
``train_params`` the trainer's settings and the ``pretrain`` params section
``sampling``     the data order and the step seeds, functions of ``(seed, epoch, step)``
``distributed``  torchrun's ranks and the process group
``resume``       the resume checkpoint, its RNG states and fingerprint, the stop on SIGTERM / SIGINT
``inference``    trajectories and depth maps of whole sequences
"""
