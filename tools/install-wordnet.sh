#!/usr/bin/env bash
# Puts WordNet 3.0 (for METEOR) into DEST: copied from /usr/share/wordnet when Debian's
# wordnet-base is installed, else unpacked from the wordnet-base and wordnet-sense-index packages
# fetched with `apt-get download` (root only for `apt-get update` on a machine with no package lists). NLTK also wants `lexnames`, the table of
# WordNet's 45 lexicographer files, which the Debian packages leave out: it is written here.
set -euo pipefail
dest=${1:?usage: install-wordnet.sh DEST}
if [ -f "$dest/data.noun" ] && [ -f "$dest/lexnames" ]; then exit 0; fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
if [ -f /usr/share/wordnet/data.noun ]; then
  src=/usr/share/wordnet
else
  # A fresh machine may have no package lists yet: update them once and retry.
  (cd "$work" && { apt-get download wordnet-base wordnet-sense-index >/dev/null 2>&1 \
    || { apt-get update -qq >/dev/null && apt-get download wordnet-base wordnet-sense-index >/dev/null; }; })
  for deb in "$work"/*.deb; do dpkg-deb -x "$deb" "$work/root"; done
  src="$work/root/usr/share/wordnet"
fi
mkdir -p "$work/wordnet"
cp "$src"/* "$work/wordnet/"
if [ ! -f "$work/wordnet/lexnames" ]; then
  i=0
  for entry in adj.all:3 adj.pert:3 adv.all:4 noun.Tops:1 noun.act:1 noun.animal:1 noun.artifact:1 \
      noun.attribute:1 noun.body:1 noun.cognition:1 noun.communication:1 noun.event:1 noun.feeling:1 \
      noun.food:1 noun.group:1 noun.location:1 noun.motive:1 noun.object:1 noun.person:1 \
      noun.phenomenon:1 noun.plant:1 noun.possession:1 noun.process:1 noun.quantity:1 noun.relation:1 \
      noun.shape:1 noun.state:1 noun.substance:1 noun.time:1 verb.body:2 verb.change:2 verb.cognition:2 \
      verb.communication:2 verb.competition:2 verb.consumption:2 verb.contact:2 verb.creation:2 \
      verb.emotion:2 verb.motion:2 verb.perception:2 verb.possession:2 verb.social:2 verb.stative:2 \
      verb.weather:2 adj.ppl:3; do
    printf '%02d\t%s\t%s\n' "$i" "${entry%%:*}" "${entry##*:}" >> "$work/wordnet/lexnames"
    i=$((i + 1))
  done
fi
mkdir -p "$(dirname "$dest")"
rm -rf "$dest"
mv "$work/wordnet" "$dest"
echo "WordNet installed in $dest"
