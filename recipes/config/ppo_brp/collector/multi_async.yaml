# TorchRL's MultiAsyncCollector: collector.workers processes; each rollout is the first ready worker's
kind: multi_async
workers: 2
