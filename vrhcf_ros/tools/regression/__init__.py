"""Regression harness: replay a bag into a real `register_node` process and score its output.

Three pieces and their composition:
- `node_process`: the node as a subprocess (`NodeProcess`: ROS arguments, log, SIGINT stop);
- `collector`: subscriptions that keep what the node publishes (`Collector`);
- `scorer`: pure scoring of the received transforms against the bag's ground truth
  (`score_outputs`, `RegressionReport`: RR, latencies, drop counters), no ROS needed;
- `harness`: `run_regression(bag, ...)` wires them to `BagPlayer`; `main` is the command line,
  `python -m vrhcf_ros.tools.regression BAG --min-rr 0.8`.
"""
from vrhcf_ros.tools.regression.collector import (
    OPTIONAL_STREAMS,
    Collector,
    Received,
    parse_diagnostic_value,
)
from vrhcf_ros.tools.regression.harness import (
    BagTopics,
    PublicationLog,
    RegressionError,
    main,
    resolve_topics,
    run_regression,
)
from vrhcf_ros.tools.regression.node_process import (
    NODE_NAME,
    NodeProcess,
    format_parameter,
    ros_environment,
)
from vrhcf_ros.tools.regression.scorer import (
    GroundTruthLookup,
    OutputRecord,
    ReceivedTransform,
    RegressionReport,
    SourcePublication,
    drained,
    node_received,
    pairs_accounted,
    score_output,
    score_outputs,
)

__all__ = [
    'BagTopics', 'Collector', 'GroundTruthLookup', 'NODE_NAME', 'NodeProcess', 'OPTIONAL_STREAMS',
    'OutputRecord', 'PublicationLog', 'Received', 'ReceivedTransform', 'RegressionError',
    'RegressionReport', 'SourcePublication', 'drained', 'format_parameter', 'main',
    'node_received', 'pairs_accounted', 'parse_diagnostic_value', 'resolve_topics',
    'ros_environment', 'run_regression', 'score_output', 'score_outputs',
]
