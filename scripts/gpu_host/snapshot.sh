#!/usr/bin/env bash
# usage: bash scripts/gpu_host/snapshot.sh [BANK ...]   (on the local machine, from the repository root)
# Builds .gpusrc, the code a remote GPU host runs: the committed HEAD (git archive), with only the banks named (e.g.
# pretrained/thin_obstacle/transformer_s1; none named: no bank) and the kernel cache .gpucache/wcache.tgz (kept from
# the previous .gpusrc, or taken from ./.gpucache). Then it checks the host's carry limit, CARRY_LIMIT_MIB (default
# 64: the MiB a command may take to the host with the working tree): the tracked banks (pretrained/) with the
# snapshot, or with the largest staged package part (.gpu<N>/part.*), can exceed it, and it says when pretrained/
# must be moved out of the working tree while the tree is carried (and moved back after).
set -euo pipefail
mib=${CARRY_LIMIT_MIB:-64}
[[ $mib =~ ^[0-9]+$ ]] && [ "$mib" -gt 0 ] || { echo "snapshot.sh: CARRY_LIMIT_MIB must be a positive number of MiB, got '$mib'" >&2; exit 2; }
limit=$((10#$mib * 1024 * 1024))
for b in "$@"; do
  git cat-file -e "HEAD:${b%/}" 2> /dev/null || { echo "snapshot.sh: no bank '$b' in HEAD (commit it first)" >&2; exit 2; }
done
cache=""
for c in .gpusrc/.gpucache/wcache.tgz .gpucache/wcache.tgz; do
  [ -f "$c" ] && { cache=$(mktemp); cp "$c" "$cache"; break; }
done
rm -rf .gpusrc && mkdir .gpusrc
git archive HEAD | tar -x -C .gpusrc
rm -rf .gpusrc/pretrained
for b in "$@"; do git archive HEAD "$b" | tar -x -C .gpusrc; done
if [ -n "$cache" ]; then
  mkdir -p .gpusrc/.gpucache && mv "$cache" .gpusrc/.gpucache/wcache.tgz
else
  echo "snapshot.sh: no kernel cache found (.gpucache/wcache.tgz): the GPU host compiles every kernel" >&2
fi
src=$(du -sb .gpusrc | cut -f1)
tree=$({ git ls-files -z | xargs -0 stat -c %s 2> /dev/null || true; } | awk '{s += $1} END {print s + 0}')
part=$({ stat -c %s .gpu[0-9]*/part.* 2> /dev/null || true; } | sort -n | tail -1)
echo "snapshot .gpusrc: $((src / 1048576)) MiB (HEAD $(git rev-parse --short HEAD), banks: ${*:-none})"
echo "tracked working tree: $((tree / 1048576)) MiB; largest wheel part: $((${part:-0} / 1048576)) MiB"
if [ "$((tree + src))" -gt "$limit" ] || [ "$((tree + ${part:-0}))" -gt "$limit" ]; then
  echo "over the $mib MiB carry limit with the working tree: move pretrained/ out of it while the tree is carried" \
       "(mv pretrained /tmp/pretrained_hold; back after: mv /tmp/pretrained_hold pretrained)"
fi
