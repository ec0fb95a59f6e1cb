"""tools/benchmark_train.py's `--env` variants: what a spec means, and one-line refusals."""
import pytest


def test_env_specs(load_tool):
  tool = load_tool('benchmark_train')
  assert tool._parse_env('thp:GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.arena_max=2') == (
      'thp', {'GLIBC_TUNABLES': 'glibc.malloc.hugetlb=1:glibc.malloc.arena_max=2'})
  assert tool._parse_env('4k:GLIBC_TUNABLES=') == ('4k', {'GLIBC_TUNABLES': ''})   # empty value
  assert tool._parse_env('two:A=1,B=x=y') == ('two', {'A': '1', 'B': 'x=y'})
  # No name (the variable would be taken for one), no assignment, an empty variable.
  for spec in ('GLIBC_TUNABLES=glibc.malloc.hugetlb=1:x', 'a:X', 'a:X=1,Y', 'a:', ':X=1', 'a:=1'):
    with pytest.raises(ValueError, match='expected NAME:VAR=VALUE'):
      tool._parse_env(spec)


@pytest.mark.parametrize('argv, message', [
    (['--env', 'a:X'], 'expected NAME:VAR=VALUE'),
    (['--env', 'x:X=1', '--env', 'x:X=2'], 'same name'),
    (['--env', 'a:X=1', '--rounds', '0'], 'at least 1'),
    (['--env', 'a:X=1', '--xla', 'default:'], 'not with --official or --xla')])
def test_bad_env_flags_exit_2_with_one_line(load_tool, capsys, argv, message):
  with pytest.raises(SystemExit) as exit_:
    load_tool('benchmark_train').main(argv)
  assert exit_.value.code == 2
  assert message in capsys.readouterr().err.strip().splitlines()[-1]
