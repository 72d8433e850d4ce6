"""The MA-VLCM: backbones (``backbones``: transformers), the model (``model``: torch-geometric, peft), its
losses, trainer, checkpoints, and the MAPPO critic (``critic``). It reads the dataset of
:mod:`marl_vlcm.data`. Import submodules directly; nothing heavy loads here."""
