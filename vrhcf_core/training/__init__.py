"""Training wing: `mining` (patch pairs with ground truth), `loss` (contrastive loss and the
held-out patch-matching metric) and `loop` (`train`, `TrainOptions`). `vrhcf train` lives in
`vrhcf_core.cli.train`."""
