"""Errors a user can act on. Each names the offending key or value."""

from __future__ import annotations

from pydantic import ValidationError

EXIT_CONFIG = 2


class ConfigError(ValueError):
    """A config file or CLI value is wrong. `key` is the dotted path to it."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def config_error_from_validation(exc: ValidationError, prefix: str = "") -> ConfigError:
    """One line naming the first offending key, as the CLI prints it."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"] if not isinstance(p, int) or True)
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] in ("union_tag_invalid", "union_tag_not_found"):
        # A discriminated union (`[[faults]]` on `kind`): name the tag's own key, not only its table.
        ctx = err.get("ctx", {})
        tag_key = str(ctx.get("discriminator", "kind")).strip("'")
        loc = f"{loc}.{tag_key}" if loc else tag_key
        msg = (f"unknown {tag_key} {ctx.get('tag')!r}; expected one of {ctx.get('expected_tags')}"
               if err["type"] == "union_tag_invalid" else "required")
        return ConfigError(prefix + loc, msg)
    elif msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
        # Validators raise "key: reason"; put the key into the path.
        head, sep, tail = msg.partition(": ")
        if sep and " " not in head:
            loc = f"{loc}.{head}" if loc else head
            msg = tail
    value = err.get("input")
    if err["type"] != "extra_forbidden" and not isinstance(value, dict | list) and value is not None:
        msg = f"{msg} (got {value!r})"
    return ConfigError(prefix + (loc or "<root>"), msg)
