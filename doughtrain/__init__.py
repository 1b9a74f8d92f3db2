"""doughtrain: learning dough representations and dynamics from a published doughbuild dataset.

Reads only the published zarr format (never imports doughbuild or stages).

    data.py        load the published arrays into RAM; normalisation; transitions; augmentation
    ops.py         FPS, kNN, ball query, Chamfer (KD-tree index trick on CPU)
    models.py      PointNet / PointNet++ / Point Transformer encoders, MLP / folding decoders,
                   AutoEncoder, DynamicsModel (one config dataclass each)
    train.py       TrainConfig, fit_autoencoder, fit_dynamics (strategies A, B, C; cd / latent loss)
    evaluate.py    test metrics beside the no-change baseline and the resampling floor; rollouts
    checkpoint.py  run folders, versioned checkpoints, load_model(...).predict(points_m, action_m)
    plots.py       PNG figures
    synthetic.py   a small dataset in the published layout, for tests and benchmarks
    cli.py         `doughtrain fit-ae | fit-dynamics | evaluate | rollout | info`
"""

__version__ = "0.1.0"
