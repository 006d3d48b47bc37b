"""Secrets stay off command lines, where every user of a host can read them
(``/proc/PID/cmdline``, ``ps``): no ``farm --redis URL``, no password or token as an
argument in the docs' commands or in the deployment files' comments.
"""

from __future__ import annotations

import re

from deploy_testing import (
    DOCKER,
    K8S,
    ROOT,
    SLURM,
    SLURM_README,
    logical_shell_lines,
    markdown_code,
    readme_deployment_section,
    shell_words,
)
from farm_calls import all_farm_calls

#: scheme://user:password@ with a literal or substituted password.
CREDENTIAL_URL = re.compile(r"\b[a-z][a-z0-9+]*://[^\s/@'\"]*:[^\s/@'\"]+@")
SECRET_FILE_READ = re.compile(r"\$\(\s*cat\s+[^)]*(password|token|secret|credentials)", re.I)
ASSIGNMENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*=")


def command_argvs(line: str) -> list[str]:
    """Each simple command of a shell line as one string of its arguments, without the
    leading VAR=value assignments (the command's environment, not its argv) and
    without pure assignments (`export VAR=...`, a builtin: no process gets an argv)."""
    try:
        tokens = shell_words(line)
    except ValueError:
        return [line]
    commands: list[list[str]] = [[]]
    for tok in tokens:
        if tok in ("&&", "||", "|", ";", "&", ";;"):
            commands.append([])
        else:
            commands[-1].append(tok)
    argvs = []
    for words in commands:
        if words and words[0] in ("export", "readonly", "local"):
            words = words[1:]
        while words and ASSIGNMENT.match(words[0]):
            words = words[1:]
        if words:
            argvs.append(" ".join(words))
    return argvs


def argv_secret_problems(line: str, *, farm_flag: bool = True) -> list[str]:
    """Why a command line would put a password or token in some process's argv."""
    problems = []
    for argv in command_argvs(line):
        if re.search(r"--from-literal[ =]", argv):
            problems.append("kubectl --from-literal: the secret is in kubectl's argv")
        if re.search(r"\bredis-cli\b.*\s(-a|--pass|--askpass-file)\b", argv):
            problems.append("redis-cli -a: use REDISCLI_AUTH in the environment")
        if "--requirepass" in argv:
            problems.append("redis-server --requirepass: put it in a config file")
        if CREDENTIAL_URL.search(argv):
            problems.append("a URL with a password as an argument")
        if SECRET_FILE_READ.search(argv):
            problems.append("a secret file's content as an argument")
        if farm_flag and re.search(r"(^|[\s/])farm\s.*--redis([ =]|$)", argv):
            problems.append("farm --redis: leave it off, farm reads FARM_REDIS_URL")
    return problems


def test_the_argv_secret_check_really_checks() -> None:
    for bad in [
        'kubectl create secret generic r --from-literal=password="$(openssl rand -hex 32)"',
        'redis-cli -a "$(cat ~/.config/blanketgen-farm/redis_password)" -h r shutdown',
        "redis-server redis.conf --requirepass hunter2",
        'celery -A x worker -b "redis://:$PW@host:6379/0"',
        '.venv/bin/farm status --redis "$FARM_REDIS_URL" --watch',
        "farm worker --redis=redis://host",
        "printf 'requirepass %s' \"$(cat ~/.config/blanketgen-farm/redis_password)\" > r.conf",
        'cd x && farm dashboard --redis "$URL"',
    ]:
        assert argv_secret_problems(bad), bad
    for good in [
        "kubectl create secret generic farm-redis --from-file=password=<(openssl rand -hex 32)",
        'REDISCLI_AUTH="$(cat ~/.config/blanketgen-farm/redis_password)" redis-cli -h r shutdown',
        'export FARM_REDIS_URL="redis://:$(cat ~/.config/blanketgen-farm/redis_password)@h:6379/0"',
        "FARM_REDIS_URL=redis://:pw@h:6379/0 farm status",
        ".venv/bin/farm status --watch",
        "{ printf 'requirepass '; cat ~/.config/blanketgen-farm/redis_password; } > r.conf",
    ]:
        assert not argv_secret_problems(good), good


def inline_code(text: str) -> list[str]:
    return re.findall(r"`([^`\n]+)`", text)


def test_no_farm_call_passes_the_redis_url_on_its_command_line() -> None:
    """Every `farm ...` the images, compose, the manifests, the Slurm script and the
    docs run takes the URL from FARM_REDIS_URL, not `--redis URL`."""
    leaks = [
        str(c)
        for c in all_farm_calls()
        if any(a == "--redis" or a.startswith("--redis=") for a in c.argv)
    ]
    assert not leaks, "farm --redis puts the Redis password in argv:\n" + "\n".join(leaks)


def test_docs_keep_passwords_off_command_lines() -> None:
    section, offset = readme_deployment_section()
    docs = {
        "README.md": (section, offset),
        str(SLURM_README.relative_to(ROOT)): (SLURM_README.read_text(), 0),
    }
    problems = []
    for where, (text, base) in docs.items():
        for line_offset, code in markdown_code(text):
            for number, line in logical_shell_lines(code):
                for why in argv_secret_problems(line):
                    problems.append(f"{where}:{base + line_offset + number}: {why}: {line}")
        for span in inline_code(text):
            for why in argv_secret_problems(span):
                problems.append(f"{where} (inline): {why}: {span}")
    # Commands shown in the deployment files' comments (how to create the Secrets ...).
    files = [p for p in [*DOCKER.iterdir(), *K8S.rglob("*"), *SLURM.iterdir()] if p.is_file()]
    for path in files:
        if path.suffix == ".md":
            continue
        for number, raw in enumerate(path.read_text().splitlines(), 1):
            line = raw.strip()
            if line.startswith("#"):
                comment = line.lstrip("#").strip()
                for why in argv_secret_problems(comment, farm_flag=False):
                    problems.append(f"{path.relative_to(ROOT)}:{number}: {why}: {comment}")
    assert not problems, "\n".join(problems)
