"""Per-robot access control: who may drive which robot on a shared Zenoh network.

:func:`access_control` builds the ``access_control`` section of a hub's Zenoh config (Zenoh 1.x
ACL: ``rules``, ``subjects``, ``policies``, ``default_permission``). A subject (a user name of
user/password authentication, or a certificate common name of mutual TLS) may put the *drive
keys* of a robot, ``epuck/<robot>/cmd/wheels``, ``job/request`` and ``job/cancel``, only for the
robots it is granted; every subject may subscribe, query, reply, declare queryables and
liveliness tokens anywhere, and put the other keys of the message catalogue (``link/*``,
``learner/*``, ``exec/*``, ``fault``).

How Zenoh decides (``zenoh/src/net/routing/interceptor/authorization.rs``): for each subject a
session matches, a deny rule that covers the key wins over an allow rule, and with
``default_permission: "deny"`` a key no allow rule covers is denied; the session may act when
*any* of its subjects allows. A rule covers a key when the rule's key expression includes it.
Hence the shape of the section:

* ``anyone`` (an empty subject: every session) is allowed everything but puts and deletes on
  ``**``, and puts and deletes on the catalogue's other keys (``epuck/*/link/**``, …);
* each grantee's own subject is allowed puts and deletes of the drive keys of its robots.

Puts are allowed on named keys rather than on ``**`` minus the drive keys because Zenoh
delivers a put on a wildcard key expression (``epuck/**``, ``epuck/*/cmd/wheels``) to every
matching subscriber: no deny rule short of ``**`` would cover all of them, whereas no allow
rule here covers a wildcard that reaches a drive key. Keys outside the catalogue cannot be put
through a hub with this section. Rules filter what the hub receives (``ingress``); what it
forwards (``egress``) is allowed, so the link node of a robot gets its driver's commands.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

from epuck_hil import messages

DRIVE_SUFFIXES = ("cmd/wheels", "job/request", "job/cancel")
"""The keys that move a robot or start and stop its jobs: put only by the robot's grantees."""

SUBJECT_KINDS = ("usernames", "cert_common_names")
"""How a grantee is recognised: its user name (``transport/auth/usrpwd``) or the common name of
the certificate it shows over mutual TLS (``transport/link/tls/enable_mtls``)."""

ALL_ROBOTS = "*"
"""A robot name in a grant that stands for every robot."""

WRITE_MESSAGES = ("put", "delete")
"""The ACL message kinds that carry data to subscribers."""

OTHER_MESSAGES = ("declare_subscriber", "query", "reply", "declare_queryable",
                  "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
"""Every other ACL message kind of Zenoh 1.x: allowed to everyone on every key."""

ANYONE = "anyone"
"""Id of the subject that matches every session (an empty subject is a wildcard)."""


class AccessControlError(ValueError):
    """A grant that cannot be expressed: bad subject kind, subject or robot name."""


def catalogue_publish_keys() -> list[str]:
    """The key expressions everyone may put: the catalogue's keys minus the drive keys, as
    ``epuck/*/<first chunk>/**`` where no drive key shares that chunk, else key by key."""
    drive = set(DRIVE_SUFFIXES)
    chunks = {suffix.split("/")[0] for suffix in drive}
    keys: set[str] = set()
    for suffix in messages.KEYS:
        if suffix in drive:
            continue
        head = suffix.split("/")[0]
        keys.add(f"{messages.KEY_ROOT}/*/{suffix}" if head in chunks
                 else f"{messages.KEY_ROOT}/*/{head}/**")
    return sorted(keys)


def _drive_keys(robot: str) -> list[str]:
    if robot != ALL_ROBOTS:
        try:
            messages.key(robot, "x")
        except ValueError as err:
            raise AccessControlError(str(err)) from None
    return [f"{messages.KEY_ROOT}/{robot}/{suffix}" for suffix in DRIVE_SUFFIXES]


def access_control(drivers: Mapping[str, Sequence[str]], *,
                   subject: str = "usernames") -> dict[str, Any]:
    """The ``access_control`` section for a hub: ``drivers`` maps each subject (a user name, or
    a certificate common name with ``subject="cert_common_names"``) to the robots it may drive
    (``"*"``: every robot). A subject granted no robot may still join, watch and publish the
    non-drive keys; so may any session the hub admits that no grant names.

    Raises :class:`AccessControlError` for an unknown ``subject`` kind, an empty or non-string
    subject name, or a robot name that is not one key chunk.
    """
    if subject not in SUBJECT_KINDS:
        raise AccessControlError(f"subject kind {subject!r}: expected one of "
                                 f"{', '.join(SUBJECT_KINDS)}")
    rules: list[dict[str, Any]] = [
        {"id": "everyone-watches", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": list(OTHER_MESSAGES), "key_exprs": ["**"]},
        {"id": "hub-forwards", "permission": "allow", "flows": ["egress"],
         "messages": list(WRITE_MESSAGES), "key_exprs": ["**"]},
        {"id": "everyone-publishes", "permission": "allow", "flows": ["ingress"],
         "messages": list(WRITE_MESSAGES), "key_exprs": catalogue_publish_keys()},
    ]
    subjects: list[dict[str, Any]] = [{"id": ANYONE}]
    policies: list[dict[str, Any]] = [
        {"id": "everyone", "subjects": [ANYONE],
         "rules": ["everyone-watches", "hub-forwards", "everyone-publishes"]},
    ]
    for index, (name, robots) in enumerate(sorted(drivers.items())):
        if not isinstance(name, str) or not name.strip():
            raise AccessControlError(f"subject name {name!r}: must be a non-empty string")
        if isinstance(robots, str):
            robots = [robots]
        keys = sorted({key for robot in robots for key in _drive_keys(robot)})
        if not keys:
            continue
        subject_id, rule_id = f"grantee-{index}", f"drive-{index}"
        subjects.append({"id": subject_id, subject: [name]})
        rules.append({"id": rule_id, "permission": "allow", "flows": ["ingress"],
                      "messages": list(WRITE_MESSAGES), "key_exprs": keys})
        policies.append({"id": f"drives-{index}", "subjects": [subject_id], "rules": [rule_id]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def apply_access_control(config: zenoh.Config, section: Mapping[str, Any]) -> zenoh.Config:
    """Put ``section`` (from :func:`access_control`) into ``config`` as its ``access_control``
    and return ``config``. Zenoh checks the section's shape here (a malformed one raises
    :class:`AccessControlError`); the rules and subjects are checked when the session opens.
    The hub's config must authenticate the subjects: ``transport/auth/usrpwd`` for user names,
    mutual TLS (``transport/link/tls/enable_mtls``) for certificate common names."""
    try:
        config.insert_json5("access_control", json.dumps(dict(section)))
    except Exception as err:  # zenoh.ZError: a field of the wrong type or an unknown field
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise AccessControlError(f"access_control section refused by Zenoh: {first}") from err
    return config


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m epuck_hil.acl [--cert-common-names] NAME=ROBOT[,ROBOT…]…``: print the
    ``access_control`` section for those grants as JSON, to paste into a hub's config."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(
        prog="python -m epuck_hil.acl",
        description="Print the Zenoh access_control section that lets each NAME drive only its "
                    "robots (paste it into the hub's config).")
    parser.add_argument("--cert-common-names", action="store_true",
                        help="NAMEs are certificate common names (mutual TLS), not user names")
    parser.add_argument("grants", nargs="+", metavar="NAME=ROBOT[,ROBOT...]",
                        help="who may drive which robots ('*': every robot)")
    args = parser.parse_args(argv)
    drivers: dict[str, list[str]] = {}
    for grant in args.grants:
        name, sep, robots = grant.partition("=")
        if not sep or not name or not robots:
            parser.error(f"{grant!r}: expected NAME=ROBOT[,ROBOT...]")
        drivers.setdefault(name, []).extend(r for r in robots.split(",") if r)
    try:
        section = access_control(drivers, subject="cert_common_names" if args.cert_common_names
                                 else "usernames")
    except AccessControlError as err:
        parser.error(str(err))
    sys.stdout.write(json.dumps({"access_control": section}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
