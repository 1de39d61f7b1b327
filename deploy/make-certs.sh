#!/bin/sh
# A test certificate authority and the certificates of the two-host layout's Zenoh TLS with mutual authentication
# (configs/zenoh/orin.json5 and laptop.json5 name these files; the runtime finds them in $MMBEV_ZENOH_CERTS).
#
#   deploy/make-certs.sh [-c CLIENT]... [-d DAYS] OUT_DIR [SAN]...
#
#   OUT_DIR  the certificate folder (created): what compose mounts into the containers, so never the CA's key. The
#            CA's private key goes to OUT_DIR.ca/ca.key beside it (MMBEV_CA_DIR overrides), never mounted. An
#            existing ca.pem + CA key is reused, so running the script again only issues new certificates from the
#            same CA; the leaf files it names are overwritten.
#   SAN      the router's names exactly as the laptop dials them in its tls/ endpoint (the laptop checks the router
#            certificate against that name: transport.link.tls.verify_name_on_connect), e.g. DNS:orin.local
#            IP:192.168.1.20. Default: DNS:orin.local.
#   -c NAME  issue the client certificate NAME.pem / NAME.key with common name mmbev-NAME (repeatable; default:
#            laptop). The Orin router's access-control policy grants by common name: mmbev-laptop is the laptop's
#            services (ingest, sync, coordinator, control); any other name, even from this CA, is denied everything.
#   -d DAYS  validity of every certificate issued (default 365).
#
# Files (PEM; keys are PKCS#8 EC P-256, mode 600, owned by uid 10001 -- the images' user -- when run as root):
#   ca.pem              the CA certificate: copy to both hosts
#   ../OUT_DIR.ca/ca.key  the CA private key: only for issuing, keep it OFF both hosts in a real deployment
#   router.pem/.key     the Orin router's listening certificate (CN mmbev-router, the SANs above): Orin only
#   NAME.pem/.key       a client certificate (CN mmbev-NAME): the laptop only
#
# Example, for an Orin at 192.168.1.20 (then copy ca.pem + router.* to the Orin, ca.pem + laptop.* to the laptop):
#   deploy/make-certs.sh deploy/certs DNS:orin.local IP:192.168.1.20
#   export MMBEV_ZENOH_CERTS=$PWD/deploy/certs
# This is a test CA: for production, issue the same files from your own PKI (same names, CN mmbev-laptop).
set -eu

usage() { sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }

clients=""
days=365
while getopts "c:d:h" opt; do
    case "$opt" in
        c) clients="$clients $OPTARG" ;;
        d) days="$OPTARG" ;;
        *) usage ;;
    esac
done
shift $((OPTIND - 1))
[ $# -ge 1 ] || usage
out="$1"
shift
[ -n "$clients" ] || clients="laptop"
case "$days" in ''|*[!0-9]*) echo "make-certs: -d wants a number of days, got '$days'" >&2; exit 2 ;; esac
if [ $# -eq 0 ]; then set -- DNS:orin.local; fi
sans=""
for san in "$@"; do
    case "$san" in
        DNS:?*|IP:?*) sans="${sans:+$sans,}$san" ;;
        *) echo "make-certs: a SAN looks like DNS:orin.local or IP:192.168.1.20, got '$san'" >&2; exit 2 ;;
    esac
done
for name in $clients; do
    case "$name" in
        router|ca|*[!A-Za-z0-9_-]*) echo "make-certs: client name '$name' must be [A-Za-z0-9_-] and not router/ca" >&2
                                    exit 2 ;;
    esac
done
command -v openssl >/dev/null || { echo "make-certs: openssl not found" >&2; exit 1; }

umask 077
mkdir -p "$out"
cadir="${MMBEV_CA_DIR:-${out%/}.ca}"
mkdir -p "$cadir"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ -f "$out/ca.key" ] && [ ! -f "$cadir/ca.key" ]; then  # an older layout kept the CA key in the mounted folder
    mv "$out/ca.key" "$cadir/ca.key"
    echo "moved the CA key out of the mounted folder: $cadir/ca.key"
fi
rm -f "$out/ca.key"
if [ -f "$out/ca.pem" ] && [ -f "$cadir/ca.key" ]; then
    echo "reusing the CA in $out/ca.pem"
else
    newkey "$cadir/ca.key"
    cat > "$tmp/ca.cnf" <<EOF
[req]
distinguished_name = dn
prompt = no
x509_extensions = v3_ca
[dn]
CN = mmbev test CA
[v3_ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
    openssl req -x509 -new -config "$tmp/ca.cnf" -key "$cadir/ca.key" -sha256 -days "$days" -out "$out/ca.pem"
    echo "made the CA $out/ca.pem"
fi

# issue STEM CN EXTENDED_KEY_USAGE [SAN_LIST]
issue() {
    newkey "$out/$1.key"
    openssl req -new -key "$out/$1.key" -subj "/CN=$2" -out "$tmp/$1.csr"
    {
        echo "basicConstraints = critical, CA:FALSE"
        echo "keyUsage = critical, digitalSignature"
        echo "extendedKeyUsage = $3"
        echo "subjectKeyIdentifier = hash"
        echo "authorityKeyIdentifier = keyid, issuer"
        if [ -n "${4:-}" ]; then echo "subjectAltName = $4"; fi
    } > "$tmp/$1.ext"
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$cadir/ca.key" -set_serial "0x$(openssl rand -hex 16)" \
        -sha256 -days "$days" -extfile "$tmp/$1.ext" -out "$out/$1.pem" 2>/dev/null
    openssl verify -CAfile "$out/ca.pem" "$out/$1.pem" >/dev/null
    echo "issued $out/$1.pem (CN $2${4:+, $4})"
}

issue router mmbev-router serverAuth "$sans"
for name in $clients; do
    issue "$name" "mmbev-$name" clientAuth
done
chmod 600 "$out"/*.key
chmod 644 "$out"/*.pem
chmod 755 "$out"
# the images run as uid 10001: give it the keys (as root), or say how
if [ "$(id -u)" = 0 ]; then
    chown 10001 "$out"/*.key
else
    echo "note: the containers run as uid 10001 and cannot read these keys; before docker compose up:" >&2
    echo "  sudo chown 10001 $out/*.key" >&2
fi
