#!/usr/bin/env bash
# Certificates for Zenoh over mutual TLS (deploy/README.md, section 5), X.509 v3 as rustls needs:
# a CA (basicConstraints CA:TRUE), a router certificate whose subjectAltName holds the router's
# host name, and one client certificate per name (extendedKeyUsage clientAuth); a client's common
# name is the subject `cert_common_names` in deploy/zenoh/router-acl.json5 matches.
#
#   deploy/zenoh/make-certs.sh OUTDIR [NAMES...]
#
# NAMES default to: world uav1 uav2 uav3 uav4 observer. ROUTER_HOST (default localhost) is the
# router's host name; the router certificate names it, localhost and 127.0.0.1 (the world on the
# ground machine connects over loopback). DAYS (default 825) is the validity.
# Files already in OUTDIR are kept: run again with a new name (e.g. uav5) and it is signed by the
# existing CA. Keys are written mode 0600; keep ca-key.pem off the vehicles.
set -euo pipefail

if [ $# -lt 1 ] || [ "${1#-}" != "$1" ]; then
    echo "usage: $0 OUTDIR [NAMES...]   (default names: world uav1 uav2 uav3 uav4 observer)" >&2
    exit 2
fi
out=$1
shift
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(world uav1 uav2 uav3 uav4 observer)
host=${ROUTER_HOST:-localhost}
days=${DAYS:-825}

for name in "$host" "${names[@]}"; do
    if ! [[ $name =~ ^[A-Za-z0-9][A-Za-z0-9._-]*$ ]]; then
        echo "$0: bad name '$name' (letters, digits, . _ - only)" >&2
        exit 2
    fi
done

mkdir -p "$out"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

# a key and a v3 certificate signed by the CA: leaf FILE CN USAGE SAN (USAGE serverAuth or clientAuth)
leaf() {
    openssl req -new -newkey rsa:2048 -nodes -subj "/CN=$2" \
        -keyout "$out/$1-key.pem" -out "$tmp/$1.csr" 2>/dev/null
    cat > "$tmp/$1.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=$3
subjectAltName=$4
EOF
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -CAserial "$out/ca.srl" -CAcreateserial -days "$days" -sha256 \
        -extfile "$tmp/$1.ext" -out "$out/$1.pem" 2>/dev/null
    chmod 0644 "$out/$1.pem"
}

if [ ! -e "$out/ca.pem" ]; then
    openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$days" -subj "/CN=lbdsil CA" \
        -keyout "$out/ca-key.pem" -out "$out/ca.pem" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
    chmod 0644 "$out/ca.pem"
    echo "$out/ca.pem: new CA"
fi

if [ ! -e "$out/router.pem" ]; then
    san="DNS:$host"
    [ "$host" = localhost ] || san="$san,DNS:localhost"
    san="$san,IP:127.0.0.1"
    leaf router "$host" serverAuth "$san"
    echo "$out/router.pem: router ($san)"
fi

for name in "${names[@]}"; do
    if [ -e "$out/$name.pem" ]; then
        echo "$out/$name.pem: kept"
        continue
    fi
    leaf "$name" "$name" clientAuth "DNS:$name"
    echo "$out/$name.pem: client CN=$name"
done
