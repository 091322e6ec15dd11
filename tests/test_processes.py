"""The graph tests' start-up wait: it waits for servers, not for names a client alone puts in the graph."""

from __future__ import annotations

import pytest
from std_srvs.srv import SetBool

from tests.processes import wait_for_graph
from tests.ros_harness import RosHarness

pytestmark = pytest.mark.graph


def test_a_client_alone_does_not_count_as_the_service_being_up(graph_domain):
    client_side = RosHarness("client_only", domain_id=graph_domain)
    client_side.node.create_client(SetBool, "/not_served")
    try:
        with pytest.raises(pytest.fail.Exception, match="graph not up"):
            wait_for_graph(graph_domain, {}, ["/not_served"], timeout=2.0)
        client_side.node.create_service(SetBool, "/not_served", lambda _req, res: res)
        wait_for_graph(graph_domain, {}, ["/not_served"], timeout=30.0)
    finally:
        client_side.close()
