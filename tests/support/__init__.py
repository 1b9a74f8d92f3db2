"""Helpers shared by the test modules: bag writers, the simulated rig, builds of a test
project, publish inputs. They are not tests (nothing here is collected), and a test module
sits beside what it tests, by name (test_bagio tests stages.lib.bagio).

The rule: a test module never imports another test module (``tests.test_*``). A helper two
test modules need moves here and both import it from ``tests.support.<module>``; modules
here import no test module either. The check, in tests/test_layering.py
(``test_no_test_module_imports_another``): no import statement of any module under tests/,
relative imports resolved, names ``tests.test_*`` or a top-level ``test_*`` module.

- ``tests.support.bags``: the real bags in ../shared/real/bags, ROS1/ROS2 message builders
  (``Msgs``) and ``write_bag``.
- ``tests.support.rig``: the simulated rig, once per test session, its recording spec, and
  an episode's files.
- ``tests.support.build``: build a project in process and see what was built.
- ``tests.support.publish``: synthetic inputs of the publish stage.
"""
