"""Tiny MoS-VLA on the generated default dataset: the CPU configuration used by `make run` and the tests.

Usage:
  python train.py --config configs/tiny.py               # MoS-VLA (basis head + L1 coefficients)
  python train.py --config configs/tiny.py:baseline      # same backbone, one regression head
  python train.py --config configs/tiny.py --config.train.steps=50

Every field is documented here, where it is defined. Other configs start from this one and override fields.
"""

from ml_collections import ConfigDict

from configs.common import vit_config
from mosvla_jax.data.world.labs import default_labs

METHODS = ("mos_vla", "baseline")


def get_config(method: str = "mos_vla") -> ConfigDict:
    """Return the tiny configuration for `method` ("mos_vla" or "baseline")."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} in configs/tiny.py:<method>; choose one of {METHODS}")
    c = ConfigDict()
    c.seed = 0  # seeds parameter init, batch sampling and calibration buffers
    # "mos_vla": basis head (k x d_a) with per-dataset coefficients; "baseline": one regression head (d_a).
    c.method = method
    c.workdir = f"runs/tiny/{method}"  # checkpoints, TensorBoard events and eval results go here

    # ---------------------------------------------------------------- data
    c.data = ConfigDict()
    c.data.data_dir = "data/generated"  # TFDS data_dir holding one RLDS dataset per lab
    c.data.image_size = 64  # side of the stored RGB images of the generated dataset (pixels)
    # prompts are right-padded to this many tokens (bos included); longer is an error. The generated world's
    # longest prompt is 18 tokens; every padding token still costs the decoder a position (32 here: 19% slower)
    c.data.max_prompt_tokens = 20
    c.data.tokenizer = ""  # sentencepiece model file; "" = <data_dir>/tokenizer.model, written by the generator
    # BOUNDS_Q99-normalise each dataset's actions with its own statistics (gripper excluded), as OpenVLA does. Off
    # here: the generated labs are stored in [-1, 1] already, and per-lab scaling would erase their gain conventions.
    c.data.normalize_actions = False
    c.data.statistics_cache = ""  # folder for cached dataset statistics; "" = next to each dataset
    # "memory": load the training splits into RAM, batch = f(seed, step); "stream": the tf.data pipeline
    # (mosvla_jax.data.pipeline) for datasets that do not fit, started at the restored step on resume.
    c.data.source = "memory"
    c.data.shuffle_buffer = 10_000  # frames in the stream's shuffle buffer (OpenVLA: 256,000 for OXE)
    # OpenVLA's train-time image augmentation (90% random crop, brightness, contrast, saturation, hue), on every
    # source. On: a held-out lab with a new camera tint is then no new look to the basis, and every val L1 falls
    # (512 samples on the in-span held-out labs by 8-9%; benchmarks/README.md, "Sixth round")
    c.data.augment = True
    c.data.on_bad_data = "error"  # NaN/inf actions, empty instructions, mis-sized images: "error" or "skip"
    c.data.num_parallel_reads = 4  # RLDS files read (interleaved) at once per dataset
    c.data.tokenizer_vocab_size = 384  # vocabulary of the generated tokenizer (<= model.llm.vocab_size)
    # The datasets (the paper's lab settings), by name: one RLDS dataset each. The generated world's datasets
    # ("labs") and their fields: mosvla_jax/data/world/labs.py.
    c.data.datasets = default_labs()
    c.data.generator = ConfigDict()
    c.data.generator.seed = 1234  # the generated dataset is a pure function of this seed and the labs
    # episodes per lab in the train split: enough that 800 steps of batch 64 see each frame ~3.5 times (with 48,
    # the tiny model memorises its training frames instead of learning to see; benchmarks/README.md)
    c.data.generator.train_episodes = 120
    c.data.generator.val_episodes = 24  # episodes per lab in the val split (8 per task on average)
    c.data.generator.max_episode_steps = 40  # an episode ends when the task is done or after this many steps
    # Every episode of every lab draws its look from the same distribution, so the look never reveals the lab:
    c.data.generator.tints = ((1.0, 1.0, 1.0), (1.0, 0.9, 0.8), (0.8, 0.9, 1.0))  # RGB multipliers to pick from
    c.data.generator.max_camera_shift = 2  # camera shifted by up to this many pixels (of 64) in x and y
    # "top_down": a fixed camera over the whole table; "gripper": a wide-angle camera carried above the gripper
    # (mosvla_jax/data/world/scene.py, View), axis-aligned with the table, so it shows no lab's convention either
    c.data.generator.camera = "gripper"
    c.data.generator.distractors = 2  # blocks besides the instructed one that the camera shows (0-2)
    c.data.generator.block_size = 7.0  # half the side of a block, in pixels of a 64 px image (top-down data: 3)
    # the gripper camera's height above the gripper (world units): it sees in perspective, so the table grows as the
    # gripper descends (2.75x at touch height with 0.3), as through a wrist camera; 0 = orthographic. Without it
    # the tiny model cannot tell touch height from the table at 32 px, and pick-ups are never closed on
    # (benchmarks/README.md, "Fifth round")
    c.data.generator.camera_height = 0.3
    # std of Gaussian noise on the xyz of each action the expert's robot executes (action units; 0.15 = 0.015 world
    # units per axis and step); the labels are the corrective expert's actions in the states reached (DART). With
    # 0, no training state is ever off the expert's path, and a learned policy that drifts during its descent
    # onto a block was never shown how to steer back (benchmarks/README.md, "Fifth round").
    c.data.generator.execution_noise = 0.15

    # ---------------------------------------------------------------- model
    c.model = ConfigDict()
    c.model.image_size = 32  # images are resized to this side before the vision encoders
    c.model.action_dim = 7  # d_a: xyz delta, rpy delta, gripper
    c.model.proprio_dim = 0  # 0 = off; >0: OpenVLA-OFT proprio token (2-layer GELU MLP) after the image tokens
    c.model.dtype = "float32"  # compute dtype: "float32" or "bfloat16"
    c.model.remat = False  # rematerialise transformer layers in the backward pass (saves memory)
    # Vision encoders read the same image; their patch features are concatenated (Prismatic "fused" backbone).
    c.model.vision = ConfigDict()
    c.model.vision.dino = vit_config(
        width=32,
        depth=2,
        heads=2,
        patch=8,
        registers=4,
        class_token=True,
        layerscale=True,
        mean=(0.484375, 0.455078125, 0.40625),
        std=(0.228515625, 0.2236328125, 0.224609375),
    )
    c.model.vision.siglip = vit_config(
        width=32,
        depth=2,
        heads=2,
        patch=8,
        registers=0,
        class_token=False,
        layerscale=False,
        mean=(0.5, 0.5, 0.5),
        std=(0.5, 0.5, 0.5),
    )
    c.model.projector_hidden = 128  # hidden width of the 3-layer GELU projector (fused features -> llm width)
    c.model.llm = ConfigDict()
    c.model.llm.vocab_size = 384  # token embedding rows; at least the tokenizer's vocabulary
    c.model.llm.width = 64
    c.model.llm.depth = 2
    c.model.llm.heads = 4
    c.model.llm.kv_heads = 4  # < heads gives grouped-query attention
    c.model.llm.mlp_dim = 128  # SwiGLU hidden width
    c.model.llm.rope_theta = 10000.0
    c.model.llm.norm_eps = 1e-6  # RMSNorm epsilon
    c.model.lora = ConfigDict()
    c.model.lora.rank = 0  # LoRA rank on every backbone linear layer; 0 trains the whole model (tiny, random)
    c.model.lora.alpha = 16.0  # LoRA output is scaled by alpha / rank (OpenVLA: rank 32, alpha 16)
    # storage dtype of the base weights LoRA freezes ("float32" or "bfloat16"); the trained ones stay float32
    c.model.lora.frozen_dtype = "float32"
    # A converted OpenVLA checkpoint (`python -m mosvla_jax.convert.openvla SRC DST`) whose weights initialise the
    # vision encoders, projector and llm; "" = random init. The architecture fields above must match it.
    c.model.pretrained = ""
    c.model.head = ConfigDict()
    c.model.head.num_basis = 16 if method == "mos_vla" else 1  # k; the baseline predicts one action directly
    c.model.head.hidden = 128  # MLP-ResNet width (4096 in the paper)
    c.model.head.num_blocks = 2  # pre-LN residual blocks

    # ---------------------------------------------------------------- training
    c.train = ConfigDict()
    # MoS-VLA: 3200 one-hot warm-up steps, then 800 of the method (calibration.one_hot_warmup_steps); the basis
    # goes on learning to see up to 4000 (1600 missed issue 11's held-out targets on all three seeds; 4000 cuts
    # the in-span held-out L1 by 25-40% against 1600, benchmarks/README.md). The baseline stops at 800: its
    # val L1 is no better at 1200 (0.190 against 0.185; it cannot tell the labs apart, more steps only fit the
    # training frames), and make run must finish in 15 minutes (benchmarks/README.md).
    c.train.steps = 4000 if method == "mos_vla" else 800
    c.train.batch_size = 64  # global batch
    c.train.learning_rate = 1e-3
    c.train.warmup_steps = 10  # linear warm-up from 0, then constant (as the paper)
    c.train.lr_decay_steps = 0  # >0: the rate falls linearly to 0 over the last this many steps (0: constant)
    # weight of sum_ij (<g_i,g_j> - delta_ij)^2; at 1e-2 it stalls even a single lab's learning (benchmarks/README)
    c.train.gram_weight = 1e-4 if method == "mos_vla" else 0.0
    # the action term is the mean squared error for this many first steps, then the mean L1 (the method's loss):
    # L1's sign gradients learn the tiny model's perception slowly (benchmarks/README.md, "Basis ablations")
    c.train.l2_warmup_steps = 500
    c.train.l2_blend_steps = 200  # then move from the squared error to L1 linearly over this many steps (0: at once)
    c.train.log_every = 50  # one metrics line every this many steps
    c.train.checkpoint_every = 250  # orbax checkpoint every this many steps and at the end
    c.train.keep_checkpoints = 2  # how many recent checkpoints to keep (at least 1)
    c.train.keep_every = 0  # also keep every checkpoint whose step is a multiple of this (0: none)
    # A step with a NaN/inf loss or gradient is skipped (nothing changes); more than this many in a row stop
    # the run with the last good checkpoint intact. 0 turns the check (a device sync per step) off.
    c.train.max_bad_steps_in_a_row = 5
    # A run resumes only with the config of its checkpoint. True accepts compatible changes (more steps, the
    # learning rate, logging, saving, calibration schedule, data location, mesh), recorded in the checkpoints'
    # config_history; architecture, seed, method, data and losses never change (training/config_changes.py).
    c.train.allow_config_change = False

    # ---------------------------------------------------------------- devices
    # A mesh of all devices with axes ("data", "fsdp"); batches are split over both, large weights over fsdp.
    c.mesh = ConfigDict()
    c.mesh.data = -1  # data-parallel axis size; -1 = all devices not used by the other axis
    c.mesh.fsdp = 1  # devices each large weight (and its optimizer moments) is split over; -1 = the rest
    # Arrays with at least this many elements are split over fsdp on their largest axis it divides; smaller
    # ones (biases, norms, scalars) are replicated, where splitting would cost more in messages than it saves.
    c.mesh.min_shard_size = 2**14

    # ---------------------------------------------------------------- hosts
    # Several processes (hosts) run the same command; each reads its share of the data and calibrates the
    # datasets d with d % num_processes == its id. Unset fields come from MOSVLA_COORDINATOR_ADDRESS,
    # MOSVLA_NUM_PROCESSES, MOSVLA_PROCESS_ID.
    c.distributed = ConfigDict()
    c.distributed.num_processes = 0  # 0 or 1: one process; -1: let jax detect a TPU pod / SLURM / Open MPI job
    c.distributed.coordinator_address = ""  # host:port of process 0
    c.distributed.process_id = -2  # this process's id in [0, num_processes); -2 = from the environment

    # ---------------------------------------------------------------- coefficient calibration
    c.calibration = ConfigDict()
    c.calibration.every = 16  # refit the coefficient table every N gradient steps (and at the first); paper: 16
    c.calibration.on_restore = False  # re-fit the table when resuming (False: reuse the saved one, exact resume)
    c.calibration.buffer_size = 512  # training samples per dataset of each fit; paper: 512
    c.calibration.solver = "highs"  # least-absolute-error solver: highs (exact), cvxpy (paper), irls, lstsq
    c.calibration.forward_batch = 512  # samples per forward pass when evaluating the basis on buffers
    # Where a fit's samples come from. "buffers": each dataset's buffer_size fixed training samples, forwarded
    # through the current basis at every fit (the paper's). "recent": the basis outputs that the training steps'
    # own forwards computed over the last max_age steps, the latest buffer_size per dataset (no forward of its
    # own; a dataset with fewer than buffer_size / 4 of them is fitted on its fixed buffer).
    # Each fit every `every` steps refits one in `stagger` of the datasets, in turn, so each is refitted every
    # stagger * every steps at 1 / stagger of the cost per fit (1: all at each fit, the paper's).
    # "recent" with stagger 4: 5-7% of the calibrated steps' time instead of the paper's 39-40%, at held-out L1
    # 3-7% below the paper's over seeds 0 and 1 (benchmarks/README.md, "Cheaper calibration schemes");
    # configs/openvla_7b.py keeps the paper's.
    c.calibration.samples = "recent"
    c.calibration.max_age = 64  # "recent": pairs older than this many steps are not fitted on
    c.calibration.stagger = 4
    # With solver "irls": run the buffers' forward and the solve as one jitted computation on the mesh (buffers
    # stay on the devices, no host round trip) instead of forwarding, copying to the host and solving there.
    c.calibration.on_device = False
    # For this many first steps the table is one-hot (lab d uses basis function d; needs num_basis >= labs) and
    # nothing is fitted; LAD calibration as above from then on. 0 = off (the paper's schedule from step 0).
    # Why so many: LAD fits on a basis that cannot yet see are set by the z and gripper dimensions, which labs
    # differing only by rotation share, so their xy gradients cancel and the xy direction is never learned
    # (95 degrees median error after 800 LAD steps, 90 = chance). One head per lab learns it (38-59 degrees at
    # 800), and LAD keeps and improves it from 600 or more one-hot steps (20-22 degrees at 1200 + 400), not from
    # 400 (benchmarks/README.md, "Third round"); more of both goes on improving it (issue-11 seeds).
    c.calibration.one_hot_warmup_steps = 3200 if method == "mos_vla" else 0
    # For this many first steps the LAD fit weighs action dimension d by warmup_dim_weights[d] (d_a weights; 0
    # drops it), then the paper's unweighted fit. 0 = off.
    c.calibration.warmup_dim_weights_steps = 0
    c.calibration.warmup_dim_weights = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)

    # ---------------------------------------------------------------- evaluation
    c.eval = ConfigDict()
    # Calibration sets fitted per lab: "one_shot" / "demos<N>" are N whole training episodes of one task (scored on
    # the val episodes of that task), "samples<N>" N random training samples of every task (scored on all of val).
    c.eval.demo_counts = (1, 2, 4, 8)
    c.eval.sample_counts = (64, 512)
    c.eval.draws = 10  # draws of each demonstration set per lab (cycling through the tasks); median and quartiles
    c.eval.sample_draws = 3  # draws of each sample set per lab
    # The fit of the reported rows (see mosvla_jax/skills/fits.py): "lad" (the paper's), "lad_prior"
    # (+ prior_weight * ||alpha - mean of the training table||_1), "lad_span" (alpha in the table's affine span),
    # "lad_span_prior" (both), "lstsq". The ablation fits are computed too and reported beside it.
    # lad_span: with 16 unknowns and one ~17-step demonstration, the plain LAD fit follows the demonstration off
    # the learned span; in the table's span one demonstration acts in closed loop almost as well as 512 samples
    # (benchmarks/README.md, "One-shot fits in closed loop"). The ablation rows keep the paper's plain fit.
    c.eval.fit = "lad_span"
    c.eval.prior_weight = 1.0
    c.eval.ablation_fits = ("lad", "lad_prior", "lstsq")
    c.eval.one_shot_min_steps = 10  # a demonstration is a random training episode of at least this many steps
    c.eval.max_val_samples = 1024  # cap on val-split samples scored per dataset
    c.eval.batch_size = 512
    # closed-loop episodes per (lab, task), each in a fresh scene; MoS-VLA one-shot adapts to a demonstration of its
    # own in every episode (50 demonstrations per task: with 20 and 3-4 demonstrations per task, one bad draw
    # decided a quarter of a task's episodes)
    c.eval.closed_loop_episodes = 50
    c.eval.closed_loop_max_steps = 50  # actions per closed-loop episode before it counts as a failure
    return c
