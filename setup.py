"""Packaging of formation_control, for both ``colcon build`` (ament_python) and ``pip install .``.

One ROS package holding two Python packages, ``formation_control`` and ``sim_nodes``.

Where the console scripts go:

* ``colcon build`` runs ``setup.py install`` (or ``develop``); setup.cfg's
  ``[install] install_scripts`` / ``[develop] script_dir`` put the scripts in
  ``<prefix>/lib/formation_control/``, where ``ros2 run`` looks for them.
* ``pip install .`` builds a wheel, which ignores ``install_scripts``: the console scripts land
  in ``<prefix>/bin/``.  So that ``ros2 run`` works in a pip-installed venv too, the wheel also
  carries one small launcher per console script in ``lib/formation_control/<name>`` that execs
  ``<prefix>/bin/<name>``.  The launchers are generated at build time and are added only when the
  scripts are *not* already going to ``lib/formation_control`` (i.e. never under colcon, where
  they would clash with the real scripts).
"""

import os
import shutil
import stat
from glob import glob

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

try:  # setuptools >= 70 has its own install_data; older ones use distutils'
    from setuptools.command.install_data import install_data
except ImportError:  # pragma: no cover - depends on the setuptools version
    from distutils.command.install_data import install_data

PACKAGE = 'formation_control'
HERE = os.path.dirname(os.path.abspath(__file__))

CONSOLE_SCRIPTS = {
    'unicycle_sim': 'sim_nodes.simulator_node:main',
    'mujoco_sim': 'sim_nodes.mujoco_node:main',
    'leader_trajectory': 'formation_control.nodes.leader_trajectory:main',
    'follower_controller': 'formation_control.nodes.follower_controller:main',
    'recorder': 'formation_control.nodes.recorder:main',
    'formation-run': 'formation_control.cli.run:main',
    'formation-paper': 'formation_control.cli.paper:main',
    'formation-analyze': 'formation_control.cli.analyze:main',
    'formation-replay': 'formation_control.cli.replay:main',
    'formation-bench': 'formation_control.bench.benchmark:main',
    'formation-sweep': 'formation_control.cli.sweep:main',
}

LAUNCHER_MARKER = 'formation_control ros2-run launcher'
LAUNCHER_TEMPLATE = """\
#!/bin/sh
# {marker}: `pip install` puts the console script in <prefix>/bin,
# `ros2 run {package} {name}` looks in <prefix>/lib/{package}.
exec "$(dirname "$0")/../../bin/{name}" "$@"
"""


def config_data_files():
    """Return data_files entries installing config/ (with subfolders) to share/<package>/."""
    entries = {}
    for path in sorted(glob(os.path.join('config', '**', '*'), root_dir=HERE, recursive=True)):
        if os.path.isfile(os.path.join(HERE, path)):
            entries.setdefault(os.path.join('share', PACKAGE, os.path.dirname(path)), []).append(
                path)
    return sorted(entries.items())


def scripts_go_to_package_lib(scripts_dir):
    """Tell whether console scripts are installed to ``.../lib/<package>`` (colcon/ament)."""
    return os.path.normpath(scripts_dir or '').endswith(os.path.join('lib', PACKAGE))


def write_launchers(directory):
    """Write one executable POSIX sh launcher per console script; return their paths."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for name in sorted(CONSOLE_SCRIPTS):
        path = os.path.join(directory, name)
        with open(path, 'w', encoding='utf-8', newline='\n') as stream:
            stream.write(LAUNCHER_TEMPLATE.format(marker=LAUNCHER_MARKER, package=PACKAGE,
                                                  name=name))
        mode = os.stat(path).st_mode
        os.chmod(path, mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        paths.append(path)
    return paths


class BuildPyFromSource(build_py):
    """Build the packages from the source tree alone.

    pip builds in the source tree (``build/lib``), and setuptools copies new files over old
    ones but never removes a module that has since been moved or deleted, so a repeated
    install after a change of layout would also install the old modules.
    """

    def run(self):
        for package in ('formation_control', 'sim_nodes'):
            shutil.rmtree(os.path.join(self.build_lib, package), ignore_errors=True)
        super().run()


class InstallDataWithLaunchers(install_data):
    """install_data that adds the ``lib/<package>/<name>`` launchers for wheel (pip) installs."""

    def run(self):
        """Add the launchers unless the real scripts already go to lib/<package>."""
        scripts_dir = self.get_finalized_command('install').install_scripts
        if not scripts_go_to_package_lib(scripts_dir):
            build_base = self.get_finalized_command('build').build_base
            launchers = write_launchers(os.path.join(build_base, 'ros2_run_launchers'))
            self.data_files = list(self.data_files or []) + [
                (os.path.join('lib', PACKAGE), launchers)]
        super().run()


setup(
    name=PACKAGE,
    version='0.1.0',
    description='Leader-follower formation control (DIT-SMC + NDOB) of unicycle robots '
                'for ROS 2 Jazzy',
    long_description=open(os.path.join(HERE, 'README.md'), encoding='utf-8').read()
    if os.path.exists(os.path.join(HERE, 'README.md')) else '',
    long_description_content_type='text/markdown',
    maintainer='formation_control developers',
    maintainer_email='formation-control-dev@example.com',
    license='Apache-2.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
    ] + config_data_files(),
    python_requires='>=3.11',
    install_requires=[
        'ros-jazzy-rclpy[fastrtps]==7.1.6',
        'ros-jazzy-common-interfaces==5.3.6',
        'numpy==2.4.6',
        'mcap==1.6.0',
        'rosbags==0.11.9',
        'matplotlib==3.11.2',
        'PyYAML==6.0.4',
        # the bag writer compresses chunks itself (formation_control/bag/writer.py)
        'zstandard==0.26.0',
        'lz4==4.4.5',
        # formation-sweep runs its cases on a Dask distributed cluster with --scheduler
        'dask[distributed]==2026.8.0',
        # mujoco_sim: rigid differential-drive bases on MuJoCo's physics
        'mujoco==4.0.0',
    ],
    extras_require={
        'test': [
            'pytest==9.2.0',
            'flake8==7.5.0',
            'flake8-docstrings==1.7.0',
            # test_install_layout.py also checks a real `colcon build` (colcon-core needs
            # setuptools < 80, hence setuptools 79 in config/constraints.txt)
            'colcon-core==0.21.3',
            'colcon-ros==0.5.0',
            # a node process that hangs in a test has its native stack dumped (test helpers)
            'py-spy==0.4.3',
        ],
    },
    zip_safe=False,
    entry_points={
        'console_scripts': [
            '{} = {}'.format(name, target) for name, target in CONSOLE_SCRIPTS.items()],
    },
    cmdclass={'build_py': BuildPyFromSource, 'install_data': InstallDataWithLaunchers},
)
