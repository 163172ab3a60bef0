"""Stand-ins for the part of ROS 2's `launch` / `launch_ros` API that launch/*.launch.py use, to run
those files here (`launch` is not on PyPI, so the real package cannot be installed on this machine).

Each stand-in has the real class's constructor signature (Jazzy: the same keyword-only arguments,
so a misspelt or missing argument is a TypeError as it would be under ``ros2 launch``) and
records its arguments; `LaunchConfiguration.perform` and `OpaqueFunction.execute` behave as the
real ones do for what the files use (a launch argument's value from the context; the function
called with the context). `run_launch_file` loads a launch file against them, sets the launch
arguments as ``ros2 launch`` does (declared defaults, then the given ``name:=value`` pairs,
refusing a value outside an argument's ``choices``) and expands every `OpaqueFunction`.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class LaunchContext:
    def __init__(self, *, argv: list[str] | None = None, noninteractive: bool = False) -> None:
        self.argv = argv or []
        self.launch_configurations: dict[str, str] = {}


class LaunchDescription:
    def __init__(self, initial_entities: list[Any] | None = None, *, deprecated_reason: str | None = None) -> None:
        self.entities = list(initial_entities or [])


class DeclareLaunchArgument:
    def __init__(self, name: str, *, default_value: Any = None, description: str | None = None,
                 choices: list[str] | None = None, **kwargs: Any) -> None:
        if choices is not None and default_value is not None and default_value not in choices:
            raise ValueError(f"default_value {default_value!r} of {name!r} is not one of {choices}")  # as the real one
        self.name, self.default_value, self.description, self.choices = name, default_value, description, choices


class SetEnvironmentVariable:
    def __init__(self, name: Any, value: Any, **kwargs: Any) -> None:
        self.name, self.value = name, value


class OpaqueFunction:
    def __init__(self, *, function: Callable[..., Any], args: list[Any] | None = None,
                 kwargs: dict[str, Any] | None = None, **left_over_kwargs: Any) -> None:
        self.function, self.args, self.kwargs = function, list(args or []), dict(kwargs or {})

    def execute(self, context: LaunchContext) -> list[Any] | None:
        return self.function(context, *self.args, **self.kwargs)


class LaunchConfiguration:
    def __init__(self, variable_name: str, *, default: Any = None) -> None:
        self.variable_name, self.default = variable_name, default

    def perform(self, context: LaunchContext) -> str:
        if self.variable_name in context.launch_configurations:
            return context.launch_configurations[self.variable_name]
        if self.default is None:
            raise KeyError(f"launch configuration {self.variable_name!r} does not exist")
        return str(self.default)


class EnvironmentVariable:
    def __init__(self, name: Any, *, default_value: Any = "") -> None:
        self.name, self.default_value = name, default_value


class Node:
    def __init__(self, *, executable: str, package: str | None = None, name: str | None = None,
                 namespace: str | None = None, exec_name: str | None = None, parameters: list[Any] | None = None,
                 remappings: list[tuple[Any, Any]] | None = None, ros_arguments: list[Any] | None = None,
                 arguments: list[Any] | None = None, **kwargs: Any) -> None:
        self.executable, self.package, self.name, self.namespace = executable, package, name, namespace
        self.parameters = list(parameters or [])
        self.remappings = list(remappings or [])
        self.kwargs = kwargs  # what the real Node hands on to ExecuteProcess (output=...)


def _modules() -> dict[str, types.ModuleType]:
    launch = types.ModuleType("launch")
    launch.LaunchDescription, launch.LaunchContext = LaunchDescription, LaunchContext  # type: ignore[attr-defined]
    actions = types.ModuleType("launch.actions")
    actions.DeclareLaunchArgument = DeclareLaunchArgument  # type: ignore[attr-defined]
    actions.SetEnvironmentVariable = SetEnvironmentVariable  # type: ignore[attr-defined]
    actions.OpaqueFunction = OpaqueFunction  # type: ignore[attr-defined]
    substitutions = types.ModuleType("launch.substitutions")
    substitutions.LaunchConfiguration = LaunchConfiguration  # type: ignore[attr-defined]
    substitutions.EnvironmentVariable = EnvironmentVariable  # type: ignore[attr-defined]
    launch.actions, launch.substitutions = actions, substitutions  # type: ignore[attr-defined]
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = Node  # type: ignore[attr-defined]
    launch_ros.actions = ros_actions  # type: ignore[attr-defined]
    return {"launch": launch, "launch.actions": actions, "launch.substitutions": substitutions,
            "launch_ros": launch_ros, "launch_ros.actions": ros_actions}


@contextmanager
def _stand_ins() -> Iterator[None]:
    saved = {name: sys.modules.get(name) for name in _modules()}
    sys.modules.update(_modules())
    try:
        yield
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


@dataclass
class Launched:
    """What a launch file declared and started for one set of launch arguments."""

    module: types.ModuleType
    arguments: dict[str, DeclareLaunchArgument]
    environment: list[SetEnvironmentVariable]
    nodes: list[Node]
    configurations: dict[str, str] = field(default_factory=dict)


def run_launch_file(path: Path, launch_arguments: Mapping[str, str] | None = None) -> Launched:
    """Load ``path``, call its generate_launch_description() and expand it for ``launch_arguments``."""
    with _stand_ins():
        spec = importlib.util.spec_from_file_location(f"_launch_{path.stem.replace('.', '_')}", path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        description = module.generate_launch_description()
        assert isinstance(description, LaunchDescription)
        context = LaunchContext()
        arguments: dict[str, DeclareLaunchArgument] = {}
        environment: list[SetEnvironmentVariable] = []
        nodes: list[Node] = []
        given = dict(launch_arguments or {})
        pending = list(description.entities)
        while pending:
            entity = pending.pop(0)
            if isinstance(entity, DeclareLaunchArgument):
                arguments[entity.name] = entity
                value = given.get(entity.name, entity.default_value)
                if value is None:
                    raise ValueError(f"launch argument {entity.name!r} has no value")
                if entity.choices is not None and value not in entity.choices:
                    raise ValueError(f"{entity.name}:={value} is not one of {entity.choices}")
                context.launch_configurations[entity.name] = str(value)
            elif isinstance(entity, SetEnvironmentVariable):
                environment.append(entity)
            elif isinstance(entity, OpaqueFunction):
                pending[:0] = entity.execute(context) or []
            elif isinstance(entity, Node):
                nodes.append(entity)
            else:
                raise AssertionError(f"the launch file returned an entity the test does not know: {entity!r}")
        unknown = sorted(set(given) - set(arguments))
        if unknown:
            raise ValueError(f"launch arguments {unknown} are not declared by {path.name}")
    return Launched(module, arguments, environment, nodes, dict(context.launch_configurations))
