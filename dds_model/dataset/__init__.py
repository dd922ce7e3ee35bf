"""Synthetic datasets at scale (docs/dataset.md): ``dds render-dataset`` on Ray and a torch Dataset of its shards.

``viewpoints`` (the sampler), ``render`` (a view to images and labels, a shard to tar bytes), ``shards`` (the layout
and the manifest), ``run`` (the command: planning, resuming, Ray), ``loader`` (``ShardDataset`` for torch's DataLoader).

``dds render-dataset`` needs the ``dataset`` extra (``pip install 'dds[dataset]'``: Ray), checked before Ray is
imported (``dds_model.base.extras``); reading shards (``loader``) needs only the base install.
"""
