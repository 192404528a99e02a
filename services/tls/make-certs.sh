#!/usr/bin/env bash
# Make the TLS material of the drarl router: a private CA and a router certificate signed by it.
#
#   services/tls/make-certs.sh [OUT_DIR] [DNS_NAME...]
#   services/tls/make-certs.sh /etc/drarl/tls drarl.example.org
#
# OUT_DIR (default /etc/drarl/tls) receives:
#   ca.key      the CA's private key: keep it OFFLINE (it signs router certificates); it is
#               not needed at run time, so move it off the router machine after this script.
#   ca.crt      the CA certificate: copy it to every client (fleet.json5 / analyst.json5
#               `root_ca_certificate`); it is public.
#   router.key  the router's private key (router.json5 / all.json5 `listen_private_key`);
#               readable by the router only.
#   router.crt  the router's certificate (`listen_certificate`).
#
# The router certificate's subjectAltName lists every DNS_NAME (default drarl.example.org) plus
# `router` (the compose service name), `localhost` and 127.0.0.1: a TLS client checks the name it
# connects to against this list and refuses the connection when it is missing.
# An existing ca.key is reused (re-running the script renews only the router certificate, so
# the clients' ca.crt stays valid); delete it to start a new CA.
set -euo pipefail

out="${1:-/etc/drarl/tls}"
shift || true
names=("$@")
if [ "${#names[@]}" -eq 0 ]; then
    names=(drarl.example.org)
fi
days_ca=3650     # 10 years: the CA is offline; renewing it means redistributing ca.crt
days_router=825  # the longest validity TLS clients commonly accept for a server certificate

mkdir -p "$out"
cd "$out"
umask 077  # the keys are created readable by the owner only

if [ ! -f ca.key ]; then
    # ECDSA P-256: small, fast, supported by rustls (zenoh's TLS).
    openssl ecparam -name prime256v1 -genkey -noout -out ca.key.tmp
    openssl pkcs8 -topk8 -nocrypt -in ca.key.tmp -out ca.key
    rm -f ca.key.tmp
    openssl req -x509 -new -key ca.key -sha256 -days "$days_ca" -subj "/CN=drarl private CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.crt
fi

san="DNS:router,DNS:localhost,IP:127.0.0.1"
for name in "${names[@]}"; do
    san="DNS:${name},${san}"
done

# PKCS#8 key: the format every rustls key loader reads.
openssl ecparam -name prime256v1 -genkey -noout -out router.key.tmp
openssl pkcs8 -topk8 -nocrypt -in router.key.tmp -out router.key
rm -f router.key.tmp
openssl req -new -key router.key -subj "/CN=${names[0]}" -out router.csr
ext="$(mktemp)"
trap 'rm -f "$ext" router.csr ca.srl' EXIT
cat > "$ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=${san}
EOF
openssl x509 -req -in router.csr -CA ca.crt -CAkey ca.key -CAcreateserial -sha256 \
    -days "$days_router" -extfile "$ext" -out router.crt

chmod 644 ca.crt router.crt
chmod 600 ca.key router.key
echo "made ${out}/{ca.crt,router.key,router.crt} (SAN ${san}); move ${out}/ca.key offline"
