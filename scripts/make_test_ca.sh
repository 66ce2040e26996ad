#!/usr/bin/env bash
# Make a local *test* certificate authority and certificates for the secured zenoh setup.
#
#   scripts/make_test_ca.sh OUT_DIR [DAYS]
#
# Writes into OUT_DIR (created if missing, existing files are overwritten):
#   ca.pem / ca.key              the test CA (self-signed, CA:TRUE)
#   rover.pem / rover.key        the daemon's (listener's) certificate, CN=rover-lru,
#                                SAN = IP:127.0.0.1, IP:::1, DNS:localhost
#   operator.pem / operator.key  client certificate, CN=operator (the operator role under mTLS)
#   viewer.pem / viewer.key      client certificate, CN=viewer   (the viewer role under mTLS)
#
# Keys are ECDSA P-256 in PKCS#8 PEM (what rustls, zenoh's TLS stack, reads). The certificates are
# for tests and laptops only: the CA key sits next to the certificates, unencrypted.
# Needs openssl (1.1.1 or 3.x). Touches nothing outside OUT_DIR.
set -euo pipefail

if [[ $# -lt 1 || $# -gt 2 ]]; then
    echo "usage: $0 OUT_DIR [DAYS]" >&2
    exit 2
fi
if ! command -v openssl >/dev/null 2>&1; then
    echo "$0: openssl not found on PATH (install the openssl package)" >&2
    exit 1
fi

out=$1
days=${2:-30}
mkdir -p "$out"
cd "$out"
umask 077

newkey() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1.key" 2>/dev/null
}

# --- CA --------------------------------------------------------------------------------------
newkey ca
cat > ca.ext <<'EXT'
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EXT
openssl req -new -key ca.key -subj "/CN=rover-hil test CA" -out ca.csr
openssl x509 -req -in ca.csr -signkey ca.key -days "$days" -sha256 -extfile ca.ext -out ca.pem \
    2>/dev/null

# --- leaf certificates -----------------------------------------------------------------------
leaf() {  # name common_name extended_key_usage
    local name=$1 cn=$2 eku=$3
    newkey "$name"
    cat > "$name.ext" <<EXT
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature, keyEncipherment
extendedKeyUsage = $eku
subjectAltName = IP:127.0.0.1, IP:::1, DNS:localhost
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
EXT
    openssl req -new -key "$name.key" -subj "/CN=$cn" -out "$name.csr"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
        -sha256 -extfile "$name.ext" -out "$name.pem" 2>/dev/null
    openssl verify -CAfile ca.pem "$name.pem" >/dev/null
}

leaf rover rover-lru "serverAuth, clientAuth"
leaf operator operator "clientAuth, serverAuth"
leaf viewer viewer "clientAuth, serverAuth"

rm -f ./*.csr ./*.ext ca.srl
chmod 0644 ./*.pem
echo "test CA and certificates written to $(pwd)"
