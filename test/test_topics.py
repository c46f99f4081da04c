import pytest

from posegraph_ros.offline.topics import absolute_topic


@pytest.mark.parametrize(
    ("given", "resolved"),
    [
        ("odom", "/odom"),
        ("/odom", "/odom"),
        (" odom\n", "/odom"),  # a YAML or shell value's surrounding white space
        ("robot/odom", "/robot/odom"),
        ("/robot/odom", "/robot/odom"),
    ],
)
def test_absolute_topic_resolves_in_the_root_namespace(given, resolved):
    assert absolute_topic(given) == resolved
