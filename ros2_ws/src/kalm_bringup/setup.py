from pathlib import Path

from setuptools import setup

package = "kalm_bringup"
here = Path(__file__).parent
namespace: dict = {}
exec((here / package / "nodes.py").read_text(), namespace)


def data(folder: str) -> tuple[str, list[str]]:
    return (f"share/{package}/{folder}", sorted(str(p) for p in Path(folder).glob("*") if p.is_file()))


setup(
    name=package,
    version="0.1.0",
    packages=[package],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package}"]),
        (f"share/{package}", ["package.xml"]),
        data("launch"),
        data("config"),
        data("config/franka_ros2"),
        data("rviz"),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="KALM cell maintainers",
    maintainer_email="maintainers@kalm-cell.org",
    description="Node executables, launch files and parameters of the KALM cell.",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"{name} = {target}" for name, target in namespace["NODES"].items()]},
)
